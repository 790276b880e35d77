"""How well dense-correspondence checkpoints place the cloth's pixels on the template.

For each checkpoint and protocol, the mean over the protocol's first ``--limit`` test samples of
each sample's mean position error over the cloth's pixels (shorter sides, under the best symmetry
the cloth's texture keeps; :func:`sft.training.dense.dense_errors`), with the median and the
per-sample errors; with ``--mirror`` also with each prediction averaged with the mirror image's
(:func:`sft.learned.dense.mirror_average`). The inputs are computed once per protocol and kept
under ``--cache``.

    OMP_NUM_THREADS=1 python benchmarks/dense_accuracy.py --checkpoints sft/learned/weights/dense.pt,runs/dense/best.pt \\
        --protocols square,crumple-plain --limit 200 --json benchmarks/results/dense_accuracy.json
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoints", required=True, help="comma-separated dense checkpoints")
    parser.add_argument("--protocols", default="square,crumple-plain,plain")
    parser.add_argument("--limit", type=int, default=200)
    parser.add_argument("--data", default=None, help="where the protocols' data are kept (default $SFT_DATA)")
    parser.add_argument("--cache", type=Path, default=Path("/tmp/sft-dense-accuracy"))
    parser.add_argument("--mirror", action="store_true", help="also score each checkpoint with mirror averaging")
    parser.add_argument("--json", type=Path, required=True)
    args = parser.parse_args()

    import torch

    torch.set_num_threads(1)
    from sft.eval.protocols import get_protocol, protocol_data
    from sft.io import atomic_write_json
    from sft.learned.dense import load_dense_model
    from sft.training.dense import dense_errors
    from sft.versions import library_versions

    checkpoints = [c.strip() for c in args.checkpoints.split(",") if c.strip()]
    report: dict = {"command": "python benchmarks/dense_accuracy.py " + shlex.join(sys.argv[1:]), "limit": args.limit,
                    "unit": "shorter sides", "threads": {"torch": 1, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS")},
                    "versions": library_versions(), "protocols": {}}
    args.cache.mkdir(parents=True, exist_ok=True)
    for name in [p.strip() for p in args.protocols.split(",") if p.strip()]:
        folder = protocol_data(get_protocol(name), args.data, limit=args.limit, workers=1, progress=False)
        rows = {}
        for ckpt in checkpoints:
            model = load_dense_model(ckpt)
            # the inputs depend on the crop's size and margin only: checkpoints that share them share the cache
            cfg = model.config
            cache = args.cache / f"{name}-{cfg.image_size}-{cfg.crop_margin}.pt"
            for mirror in (False, True) if args.mirror else (False,):
                errors = dense_errors(model, folder, args.limit, cache=cache, mirror=mirror, progress=False)
                key = ckpt + (" (mirror averaged)" if mirror else "")
                rows[key] = {"mean": float(errors.mean()), "median": float(errors.median()),
                             "per_sample": [round(float(e), 5) for e in errors]}
                print(name, key, f"{rows[key]['mean']:.4f} (median {rows[key]['median']:.4f})", flush=True)
        report["protocols"][name] = rows
        atomic_write_json(args.json, report)


if __name__ == "__main__":
    main()
