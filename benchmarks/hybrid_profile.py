"""Where `hybrid`'s time goes: seconds per stage for one observation, from Python's profiler.

Each fit runs under :mod:`cProfile` (no change to the code measured); the cumulative time of the
functions that make up each stage is read from the profile:

- network: ``estimate_deformnet`` (DeformNet's forward pass and its placement);
- matches: ``texture_matches``; fold starts: ``fold_candidates``; start search: ``best_start``;
- refinement: ``_refine_runs``, what ``refine`` and ``refine_batch`` run (the final refinement and
  the start search's batched short ones), split into the splat
  renderer's forward pass (``splat``), the loss terms (``evaluate_terms``, of which ``chamfer_distance``
  and ``_coarse_rgb``), the backward pass (``Tensor.backward``), the flow correspondences
  (``flow_matches``) and Adam's optimiser step (``Adam.step``; L-BFGS's step calls the renders itself,
  so its own arithmetic is the rest of ``refine``);
- writing: ``write_results`` (mesh, figures, 3D view, result.json), timed on a few of the fits.

Stages overlap where one calls another (the start search calls ``refine``); the table says which
are parts of which. The profiler's own overhead makes every figure a little high; compare stages
with each other, and the `wall` column with `sft bench`'s seconds for the overhead.

    OMP_NUM_THREADS=1 python benchmarks/hybrid_profile.py --protocols paper,folds --limit 50 \\
        --threads 1,2 --json benchmarks/results/hybrid_profile.json
"""

from __future__ import annotations

import argparse
import cProfile
import os
import platform
import pstats
import statistics
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

# stage: (file suffix, function name) pairs whose cumulative times are summed
STAGES = {
    "network": [("sft/learned/predict.py", "estimate_deformnet")],
    "matches": [("sft/classical/matching.py", "texture_matches")],
    "fold_starts": [("sft/classical/folds.py", "fold_candidates")],
    "start_search": [("sft/pipeline/starts.py", "best_start")],
    "refine_all": [("sft/refine/refine.py", "_refine_runs")],
    "splat_forward": [("sft/render/splat.py", "splat")],
    "losses": [("sft/refine/losses.py", "evaluate_terms")],
    "chamfer": [("sft/geometry/chamfer.py", "chamfer_distance")],
    "rgb_coarse": [("sft/refine/losses.py", "_coarse_rgb")],
    "backward": [("torch/_tensor.py", "backward")],
    "flow": [("sft/refine/flow.py", "flow_matches")],
    "optimiser_step": [("torch/optim/adam.py", "step")],
    "write_results": [("sft/pipeline/folder.py", "write_results")],
}
PARTS = {"refine_all": ["splat_forward", "losses", "backward", "flow", "optimiser_step"], "losses": ["chamfer", "rgb_coarse"]}


def _stage_seconds(stats: pstats.Stats) -> dict[str, float]:
    out = {name: 0.0 for name in STAGES}
    for (path, _, func), (_, _, _, cumulative, _) in stats.stats.items():
        for name, keys in STAGES.items():
            if any(func == f and path.replace(os.sep, "/").endswith(suffix) for suffix, f in keys):
                out[name] += cumulative
    return out


def _profile_one(split, index: int, write_dir: Path | None, speed: str = "default") -> dict:
    from sft.pipeline.folder import write_results
    from sft.pipeline.registry import fit

    obs, template = split.observation(index), split.template
    profiler = cProfile.Profile()
    start = time.perf_counter()
    profiler.enable()
    result = fit(obs, template, method="hybrid", speed=speed)
    if write_dir is not None:
        write_results(write_dir / f"{index:05d}", obs, template, result, method="hybrid")
    profiler.disable()
    wall = time.perf_counter() - start
    stages = _stage_seconds(pstats.Stats(profiler))
    if write_dir is None:
        stages.pop("write_results")
    steps = result.info.get("iterations", 0)
    return {"index": index, "wall": wall, "fit_seconds": result.info.get("seconds"), "stages": stages,
            "final_iterations": steps, "final_evaluations": result.info.get("evaluations"),
            "starts_tried": result.info.get("starts_tried", 1)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--protocols", default="paper,folds")
    parser.add_argument("--data", default=None, help="where the protocols' data are kept (made if missing)")
    parser.add_argument("--limit", type=int, default=50)
    parser.add_argument("--threads", default="1,2", help="torch thread counts to profile, comma-separated")
    parser.add_argument("--write-every", type=int, default=10, help="also time write_results on every k-th fit")
    parser.add_argument("--speed", default="default", help="hybrid's speed preset: fast, default, accurate")
    parser.add_argument("--json", type=Path, required=True)
    args = parser.parse_args()

    import torch

    from sft.data import load_split
    from sft.eval.protocols import get_protocol, protocol_data
    from sft.io import atomic_write_json
    from sft.versions import library_versions

    report = {"command": "OMP_NUM_THREADS=1 python benchmarks/hybrid_profile.py " + " ".join(
        [f"--protocols {args.protocols}", f"--limit {args.limit}", f"--threads {args.threads}",
         f"--write-every {args.write_every}", f"--speed {args.speed}", f"--json {args.json}"]),
        "speed": args.speed,
        "stages": {k: [f"{s}:{f}" for s, f in v] for k, v in STAGES.items()}, "parts": PARTS,
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform()}, "versions": library_versions(), "runs": {}}
    with tempfile.TemporaryDirectory() as tmp:
        for protocol in args.protocols.split(","):
            split = load_split(protocol_data(get_protocol(protocol), args.data, limit=args.limit, progress=False),
                               allow_incomplete=True)
            for threads in (int(t) for t in args.threads.split(",")):
                torch.set_num_threads(threads)
                rows = []
                for i in range(args.limit):
                    write_dir = Path(tmp) if args.write_every and i % args.write_every == 0 else None
                    rows.append(_profile_one(split, i, write_dir, args.speed))
                    print(f"{protocol} threads={threads} sample {i}: {rows[-1]['wall']:.2f} s", flush=True)
                median = {name: statistics.median([r["stages"][name] for r in rows if name in r["stages"]])
                          for name in STAGES if any(name in r["stages"] for r in rows)}
                mean = {name: statistics.fmean([r["stages"][name] for r in rows if name in r["stages"]])
                        for name in median}
                report["runs"][f"{protocol}-threads{threads}"] = {
                    "protocol": protocol, "threads": threads, "samples": len(rows),
                    "wall_median": statistics.median(r["wall"] for r in rows),
                    "wall_mean": statistics.fmean(r["wall"] for r in rows),
                    "stage_median_seconds": median, "stage_mean_seconds": mean, "rows": rows}
                atomic_write_json(args.json, report)  # after each run: a stop loses at most one
    for name, run in report["runs"].items():
        print(name, f"wall median {run['wall_median']:.2f} s", {k: round(v, 3) for k, v in run["stage_median_seconds"].items()})


if __name__ == "__main__":
    main()
