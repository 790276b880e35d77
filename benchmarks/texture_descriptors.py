"""Texture matches with grey SIFT against opponent-colour SIFT descriptors, and with the observed
image enlarged by other factors, on benchmark samples.

For the first ``--limit`` test samples of each protocol, :func:`sft.classical.matching.texture_matches`
runs with each descriptor and each ``--upscales`` factor (a variant is named by its descriptor,
with ``-x2`` for a factor other than the default 3); a match counts as correct when its observed 3D point lies within
``--tolerance`` (template units) of the true surface point it names. Prints and writes per protocol
the mean number of matches, of correct ones, the share correct, the samples with no correct match,
and the seconds per call in one process of one thread: cold (the texture's features computed in the
call) and warm (taken from the cache that keeps them, as in a run of several fits).

    OMP_NUM_THREADS=1 SFT_DATA=/tmp/sft-data python benchmarks/texture_descriptors.py \\
        --protocols paper,folds --limit 50 --json benchmarks/results/texture_descriptors.json
    OMP_NUM_THREADS=1 SFT_DATA=/tmp/sft-data python benchmarks/texture_descriptors.py --descriptors opponent \\
        --upscales 2,3 --protocols paper,folds --limit 50 --json benchmarks/results/texture_match_upscale.json
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np

DESCRIPTORS = ("gray", "opponent")


def _variants(descriptors: list[str], upscales: list[int]) -> dict:
    from sft.classical.matching import MatchSettings

    return {(d if u == MatchSettings().upscale else f"{d}-x{u}"): MatchSettings(descriptor=d, upscale=u)
            for d in descriptors for u in upscales}


def measure(protocol: str, limit: int, tolerance: float, data: str | None, variants: dict) -> dict:
    from tqdm import tqdm

    from sft.classical.matching import _TEXTURE_FEATURES, texture_matches
    from sft.data import load_split
    from sft.eval.protocols import get_protocol, protocol_data

    split = load_split(protocol_data(get_protocol(protocol), data, limit=limit, progress=False), allow_incomplete=True)
    faces = split.template.faces.numpy()
    rows = []
    for i in tqdm(range(limit), desc=protocol, unit="sample"):
        obs, truth = split.observation(i), split.verts(i).numpy()
        row = {"index": i}
        for name, settings in variants.items():
            _TEXTURE_FEATURES.clear()  # cold: the texture's features computed in the call
            t0 = time.perf_counter()
            m = texture_matches(obs, split.template, settings)
            cold = time.perf_counter() - t0
            t0 = time.perf_counter()
            texture_matches(obs, split.template, settings)  # warm: taken from the cache
            warm = time.perf_counter() - t0
            ok = m.has_depth
            dist = np.linalg.norm(m.surface_points(truth, faces) - m.points, axis=1)[ok]
            row[name] = {"matches": int(ok.sum()), "correct": int((dist < tolerance).sum()), "seconds_cold": cold,
                         "seconds_warm": warm}
        rows.append(row)
    summary = {}
    for name in variants:
        n = np.array([r[name]["matches"] for r in rows])
        c = np.array([r[name]["correct"] for r in rows])
        summary[name] = {"matches_mean": float(n.mean()), "correct_mean": float(c.mean()),
                         "share_correct": float(c.sum() / max(1, n.sum())),
                         "samples_without_a_correct_match": int((c == 0).sum()),
                         "samples_under_half_correct": int((c < 0.5 * np.maximum(n, 1)).sum()),
                         "seconds_cold_median": float(np.median([r[name]["seconds_cold"] for r in rows])),
                         "seconds_warm_median": float(np.median([r[name]["seconds_warm"] for r in rows]))}
    return {"samples": limit, "summary": summary, "rows": rows}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--protocols", default="paper,folds")
    parser.add_argument("--descriptors", default=",".join(DESCRIPTORS))
    parser.add_argument("--upscales", default="3", help="comma-separated factors the observed image is enlarged by")
    parser.add_argument("--limit", type=int, default=50)
    parser.add_argument("--tolerance", type=float, default=0.2, help="a correct match's distance to the truth")
    parser.add_argument("--data", default=None, help="where the protocols' data are kept (made if missing)")
    parser.add_argument("--json", type=Path, required=True)
    args = parser.parse_args()

    import json

    import torch

    from sft.versions import library_versions
    from sft.io import atomic_write_json

    torch.set_num_threads(1)
    report = {
        "command": "OMP_NUM_THREADS=1 python benchmarks/texture_descriptors.py "
                   f"--descriptors {args.descriptors} --upscales {args.upscales} "
                   f"--protocols {args.protocols} --limit {args.limit} --tolerance {args.tolerance} --json {args.json}",
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "torch_threads": 1},
        "versions": library_versions(), "tolerance": args.tolerance, "protocols": {},
    }
    variants = _variants(args.descriptors.split(","), [int(u) for u in args.upscales.split(",")])
    for protocol in args.protocols.split(","):
        report["protocols"][protocol] = measure(protocol, args.limit, args.tolerance, args.data, variants)
        atomic_write_json(args.json, report)
        print(protocol, json.dumps(report["protocols"][protocol]["summary"], indent=2), flush=True)


if __name__ == "__main__":
    main()
