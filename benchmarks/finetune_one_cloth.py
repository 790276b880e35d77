"""Fine-tuning the family model for one cloth: what N training samples of that cloth buy.

A user with their own towel makes a split of it (``sft generate --template towel.obj``) and
fine-tunes the shipped family model on it (``sft train --data towel/train --init
sft/learned/weights/deformnet-family.pt``). This runs that fine-tune with the first N samples of
the split for each ``--counts`` entry (:func:`sft.training.family.train_family`, ``--epochs``
at ``--lr``, validated on ``--val``), then measures on the first ``--limit`` test samples of
``--protocol`` (a protocol of the same cloth, as that protocol's methods see it: depth only for
``square``) the network alone and, on the first ``--hybrid-limit`` of them, ``hybrid`` with each
checkpoint, against the shipped family model. Errors are symmetric mean vertex errors (over the
relabellings the cloth's texture keeps) in template units and as a share of the shorter side.
Resumable: a finished fine-tune is not run again.

    sft template grid --width 0.3 --height 0.3 --spacing 0.015 --texture plain --out /tmp/towel.obj
    sft generate --out /tmp/towel --split train --count 1200 --template /tmp/towel.obj \\
        --preset crumple --texture plain --cameras top-down --seed 7 --workers 1
    sft generate --out /tmp/towel --split val --count 60 --template /tmp/towel.obj \\
        --preset crumple --texture plain --cameras top-down --seed 8 --workers 1
    OMP_NUM_THREADS=1 python benchmarks/finetune_one_cloth.py --train /tmp/towel/train --val /tmp/towel/val \\
        --protocol square --counts 150,300,600,1200 --limit 100 --hybrid-limit 40 --out /tmp/towel-runs \\
        --json benchmarks/results/finetune_one_cloth_square.json
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")


def _errors(split, indices, depth_only, estimate):
    """Symmetric mean vertex errors of ``estimate(obs, template)`` on ``indices``, and the seconds each."""
    from sft.eval.metrics import symmetric_vertex_errors

    errors, seconds = [], []
    for i in indices:
        obs, template = split.observation(i), split.template_at(i)
        obs = obs.without_rgb() if depth_only else obs
        truth = split.verts(i)
        t0 = time.perf_counter()
        verts = estimate(obs, template)
        seconds.append(time.perf_counter() - t0)
        errors.append(float(symmetric_vertex_errors(verts, truth, template.symmetries())[0].mean()))
    return errors, seconds


def _summary(errors, seconds, side):
    import numpy as np

    return {"mean": float(np.mean(errors)), "median": float(np.median(errors)),
            "mean_fraction_of_side": float(np.mean(errors) / side), "seconds_median": float(np.median(seconds)),
            "per_sample": [round(e, 5) for e in errors]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--train", required=True, help="the cloth's training split (sft generate --template)")
    parser.add_argument("--val", required=True, help="a validation split of the same cloth")
    parser.add_argument("--protocol", default="square")
    parser.add_argument("--data", default=None, help="root of the protocol's data (made if missing)")
    parser.add_argument("--counts", default="300,1200", help="training sample counts, comma-separated")
    parser.add_argument("--epochs", type=int, default=15)
    parser.add_argument("--lr", type=float, default=3e-4)
    parser.add_argument("--limit", type=int, default=100, help="test samples for the network alone")
    parser.add_argument("--hybrid-limit", type=int, default=30, help="test samples for hybrid")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--json", type=Path, required=True)
    args = parser.parse_args()

    import torch

    torch.set_num_threads(1)
    from sft.data import load_split
    from sft.eval.protocols import get_protocol, protocol_data
    from sft.io import atomic_write_json
    from sft.learned.predict import DEFAULT_FAMILY_CHECKPOINT, DeformNetSettings, estimate_deformnet
    from sft.pipeline.registry import fit, get_method
    from sft.training.family import FamilyTrainConfig, train_family
    from sft.versions import library_versions

    proto = get_protocol(args.protocol)
    test = load_split(str(protocol_data(proto, args.data, limit=max(args.limit, args.hybrid_limit), workers=1,
                                        progress=False)), allow_incomplete=True)
    side = test.template_at(0).shorter_side
    counts = [int(c) for c in args.counts.split(",") if c.strip()]
    checkpoints = {"shipped": DEFAULT_FAMILY_CHECKPOINT}
    training = {}
    for n in counts:
        run = args.out / f"n{n}"
        config = FamilyTrainConfig(epochs=args.epochs, lr=args.lr, max_samples=n)
        t0 = time.perf_counter()
        result = train_family(args.train, run, config, val_data=args.val, init=DEFAULT_FAMILY_CHECKPOINT)
        training[f"n{n}"] = {"samples": n, "epochs": args.epochs, "lr": args.lr, "seconds_this_run": time.perf_counter() - t0,
                             "training_seconds": sum(h["seconds"] for h in result["history"]),
                             "best_val_error": result["best_val_error"], "history": result["history"]}
        checkpoints[f"n{n}"] = run / "best.pt"

    network, hybrid = {}, {}
    for name, path in checkpoints.items():
        net = DeformNetSettings(checkpoint=str(path))
        network[name] = _summary(*_errors(test, range(args.limit), proto.depth_only,
                                          lambda o, t: estimate_deformnet(o, t, net).vertices), side)
        settings = get_method("hybrid").settings().override({"network.checkpoint": str(path)})
        hybrid[name] = _summary(*_errors(test, range(args.hybrid_limit), proto.depth_only,
                                         lambda o, t: fit(o, t, method="hybrid", settings=settings).vertices), side)
        print(f"{name:10s} network {network[name]['mean']:.4f} ({100 * network[name]['mean_fraction_of_side']:.1f}%)  "
              f"hybrid {hybrid[name]['mean']:.4f} ({100 * hybrid[name]['mean_fraction_of_side']:.1f}%)")
    report = {"what": __doc__.split("\n\n")[0], "protocol": proto.to_dict(), "train": args.train, "val": args.val,
              "test_samples": {"network": args.limit, "hybrid": args.hybrid_limit}, "fine_tunes": training,
              "network": network, "hybrid": hybrid, "threads": {"torch": torch.get_num_threads(),
                                                                  "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS")},
              "machine": {"cpus": os.cpu_count(), "platform": platform.platform()}, "versions": library_versions(),
              "command": "OMP_NUM_THREADS=1 python benchmarks/finetune_one_cloth.py " + " ".join(
                  f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items() if v is not None)}
    atomic_write_json(args.json, report)


if __name__ == "__main__":
    main()
