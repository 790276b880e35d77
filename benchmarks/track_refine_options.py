"""The tracker's per-frame refinement under other settings: error against time, from a fixed start.

For each of a few frames of the first sequences of a sequence protocol, the start is what the
motion model would predict from the two true shapes before it (``v[t-1] + 0.7 (v[t-1] - v[t-2])``)
and the tracker's refinement (:attr:`sft.pipeline.track.TrackSettings.refine`, with that start as
the temporal term's prior) runs from it under each variant: the default, and the changes that
could make a refined frame cheaper (fewer splat samples per face, half the image resolution,
fewer iterations, two torch threads; and the plain L-BFGS of 20 iterations that was the default
before the smoothing metric). Every variant sees the same starts, so the errors compare
the settings alone, not the drift of a track. Errors are mean vertex errors in template units;
the seconds are wall time per frame in this process (one at a time, the variants interleaved
frame by frame so that a change in the machine's load falls on all of them alike; one untimed
refinement first).

    OMP_NUM_THREADS=1 python benchmarks/track_refine_options.py --protocol track-folds \\
        --json benchmarks/results/track_refine_options_folds.json
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np

VARIANTS = {
    "default": {},
    "subdivision 2": {"splat.subdivision": 2},
    "half resolution": {"coarse_fraction": 1.0},
    "half resolution, subdivision 1": {"coarse_fraction": 1.0, "splat.subdivision": 1},
    "10 iterations": {"iterations": 10},
    "subdivision 2, 15 iterations": {"splat.subdivision": 2, "iterations": 15},
    "default, two threads": {"threads": 2},
    "plain L-BFGS, 20 iterations": {"precondition": 0.0, "iterations": 20},
    "8 iterations": {"iterations": 8},
    "6 iterations": {"iterations": 6},
    "6 iterations, subdivision 2": {"iterations": 6, "splat.subdivision": 2},
    "4 iterations": {"iterations": 4},
    "700 points": {"max_points": 700},
    "8 iterations, 700 points": {"iterations": 8, "max_points": 700},
    "8 iterations, subdivision 2, 700 points": {"iterations": 8, "splat.subdivision": 2, "max_points": 700},
    "8 iterations, subdivision 2, 400 points": {"iterations": 8, "splat.subdivision": 2, "max_points": 400},
    "6 iterations, subdivision 2, 400 points": {"iterations": 6, "splat.subdivision": 2, "max_points": 400},
    "subdivision 2, 700 points": {"splat.subdivision": 2, "max_points": 700},
    "subdivision 2, 400 points": {"splat.subdivision": 2, "max_points": 400},
    "10 iterations, subdivision 2, 700 points": {"iterations": 10, "splat.subdivision": 2, "max_points": 700},
    "subdivision 1": {"splat.subdivision": 1},
    "subdivision 1, 16 iterations": {"splat.subdivision": 1, "iterations": 16},
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--protocol", default="track-folds")
    parser.add_argument("--sequences", type=int, default=3)
    parser.add_argument("--frames", default="6,12,18,24", help="comma-separated frame indices (each at least 2)")
    parser.add_argument("--data", default=None, help="root of the protocol's data (made if missing)")
    parser.add_argument("--variants", default=None,
                        help="names of VARIANTS to run besides 'default', separated by ';' (all when omitted)")
    parser.add_argument("--json", type=Path, required=True)
    args = parser.parse_args()

    import torch
    from tqdm import tqdm

    from sft.data import load_split
    from sft.eval.protocols import get_protocol, protocol_data
    from sft.io import atomic_write_json
    from sft.pipeline.track import TrackSettings
    from sft.refine.refine import refine
    from sft.versions import library_versions

    frames = [int(x) for x in args.frames.split(",")]
    if min(frames) < 2:
        parser.error("--frames: every frame needs two before it")
    names = [n.strip() for n in (args.variants or "").split(";") if n.strip()]
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        parser.error(f"--variants: unknown {unknown}; choose from {list(VARIANTS)}")
    chosen = VARIANTS if args.variants is None else {"default": {}} | {name: VARIANTS[name] for name in names}
    root = protocol_data(get_protocol(args.protocol), args.data, limit=args.sequences, workers=1)
    split = load_split(str(root), allow_incomplete=True)
    base = TrackSettings().refine
    settings = {name: base.override({k: v for k, v in change.items() if k != "threads"})
                for name, change in chosen.items()}
    rows = {name: {"start_error": [], "error": [], "seconds": [], "evaluations": []} for name in chosen}
    cases = [(q, t) for q in range(args.sequences) for t in frames]
    # one untimed refinement first: the imports and caches of a first call fall on none of the variants
    warm = split.sequence_verts(0)
    refine(split.sequence(0)[frames[0]], split.template_at(0), warm[frames[0] - 1], base, prior=warm[frames[0] - 1])
    for q, t in tqdm(cases, unit="frame"):
        obs, template, truth = split.sequence(q)[t], split.template_at(q), split.sequence_verts(q)
        start = truth[t - 1] + 0.7 * (truth[t - 1] - truth[t - 2])
        for name, change in chosen.items():
            torch.set_num_threads(change.get("threads", 1))
            t0 = time.perf_counter()
            result = refine(obs, template, start, settings[name], prior=start)
            seconds = time.perf_counter() - t0
            row = rows[name]
            row["start_error"].append(float((start - truth[t]).norm(dim=-1).mean()))
            row["error"].append(float((result.vertices - truth[t]).norm(dim=-1).mean()))
            row["seconds"].append(seconds)
            row["evaluations"].append(result.evaluations)
        torch.set_num_threads(1)
    summary = {name: {"start_error": float(np.mean(r["start_error"])), "error": float(np.mean(r["error"])),
                      "error_over_default": float(np.mean(r["error"]) / np.mean(rows["default"]["error"])),
                      "seconds_median": float(np.median(r["seconds"])),
                      "speedup_over_default": float(np.median(rows["default"]["seconds"]) / np.median(r["seconds"])),
                      "evaluations_mean": float(np.mean(r["evaluations"])), "settings": chosen[name]}
               for name, r in rows.items()}
    report = {"what": __doc__.split("\n\n")[0], "protocol": args.protocol, "sequences": args.sequences,
              "frames": frames, "cases": len(cases), "variants": summary, "per_frame": rows,
              "machine": {"cpus": os.cpu_count(), "platform": platform.platform()}, "versions": library_versions(),
              "command": "OMP_NUM_THREADS=1 python benchmarks/track_refine_options.py " + " ".join(
                  f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items() if v is not None)}
    atomic_write_json(args.json, report)
    for name, s in summary.items():
        print(f"{name:32s} error {s['error']:.4f} ({s['error_over_default']:.2f}x)  {1000 * s['seconds_median']:.0f} ms "
              f"({s['speedup_over_default']:.2f}x faster)  {s['evaluations_mean']:.1f} renders")


if __name__ == "__main__":
    main()
