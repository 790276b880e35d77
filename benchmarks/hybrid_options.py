"""`hybrid` with and without options, on the same test samples: mean vertex error and time.

``sft bench`` runs each method with one set of settings; this script runs ``estimate_hybrid`` with
changed settings (``--set refine.weights=wide --set refine.flow_every=40``, as ``sft fit --set``)
beside the defaults on the first
``--limit`` samples of a protocol, each sample in a worker process of one thread, and writes
per-sample errors, the start each run took and a summary. Resumes: samples already in the JSON
are not run again. With ``--interleave`` the two runs alternate sample by sample, so that their
seconds see the same load and compare.

    OMP_NUM_THREADS=1 python benchmarks/hybrid_options.py --protocol folds --limit 50 --workers 2 \\
        --set refine.weights=wide --set refine.flow_every=40 --json benchmarks/results/hybrid_folds50_wide.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np


def _run(job: tuple[str, int, dict]) -> dict:
    import torch

    torch.set_num_threads(1)
    from sft.data import load_split
    from sft.pipeline.hybrid import HybridSettings, estimate_hybrid

    root, index, options = job
    split = load_split(root, allow_incomplete=True)
    obs, truth = split.observation(index), split.verts(index)
    t0 = time.perf_counter()
    result = estimate_hybrid(obs, split.template_at(index), HybridSettings().override(options))
    seconds = time.perf_counter() - t0
    error = float((result.vertices - truth).norm(dim=-1).mean())
    return {"index": index, "mean_vertex_error": error, "seconds": seconds, "start": result.info.get("start"),
            "starts_tried": result.info.get("starts_tried", 1), "evaluations": result.info.get("evaluations")}


def summary(rows: list[dict]) -> dict:
    e = np.array([r["mean_vertex_error"] for r in rows])
    return {"samples": len(rows), "mean_vertex_error": float(e.mean()), "median": float(np.median(e)),
            "under_0.12": float((e < 0.12).mean()), "seconds_mean": float(np.mean([r["seconds"] for r in rows])),
            "seconds_median": float(np.median([r["seconds"] for r in rows])),
            "other_start_taken": int(sum(r["start"] != "network" for r in rows))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--protocol", default="folds")
    parser.add_argument("--data", default=None, help="where the protocol's data are kept (made if missing)")
    parser.add_argument("--limit", type=int, default=50)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--set", "--option", dest="option", action="append", default=[],
                        help="KEY=VALUE: a setting of HybridSettings, as `sft fit --set` (repeatable)")
    parser.add_argument("--no-baseline", action="store_true", help="skip the run with the defaults")
    parser.add_argument("--interleave", action="store_true",
                        help="run the variants sample by sample (defaults, options, next sample), so that both see "
                             "the same load and their times compare; without it, one variant after the other")
    parser.add_argument("--json", type=Path, required=True)
    args = parser.parse_args()

    from sft.eval.protocols import get_protocol, protocol_data
    from sft.versions import library_versions
    from sft.io import atomic_write_json

    from sft.pipeline.hybrid import HybridSettings
    from sft.settings import parse_assignments

    options = parse_assignments(args.option)
    HybridSettings().override(options)  # unknown keys and bad values fail before any fit
    root = str(protocol_data(get_protocol(args.protocol), args.data, limit=args.limit, progress=False))
    report = json.loads(args.json.read_text()) if args.json.is_file() else {}
    runs = report.get("runs", {})
    variants = {"options": options} if args.no_baseline else {"defaults": {}, "options": options}
    report.update(
        command="OMP_NUM_THREADS=1 python benchmarks/hybrid_options.py " + " ".join(
            [f"--protocol {args.protocol}", f"--limit {args.limit}", f"--workers {args.workers}"]
            + (["--no-baseline"] if args.no_baseline else []) + (["--interleave"] if args.interleave else [])
            + [f"--set {o}" for o in args.option] + [f"--json {args.json}"]),
        protocol=args.protocol, machine={"cpus": os.cpu_count(), "platform": platform.platform(),
                                         "torch_threads_per_worker": 1, "workers": args.workers},
        versions=library_versions(), runs=runs)
    from tqdm import tqdm

    todo = {}
    for name, opts in variants.items():
        run = runs.setdefault(name, {"options": opts, "rows": []})
        if run["options"] != opts:
            raise SystemExit(f"{args.json} holds run {name!r} with options {run['options']}, not {opts}: use another --json")
        done = {r["index"] for r in run["rows"]}
        todo[name] = [(name, (root, i, opts)) for i in range(args.limit) if i not in done]
    # Interleaved: one batch by sample index (a stable sort keeps the variants' order within a sample).
    batches = ([sorted((job for jobs in todo.values() for job in jobs), key=lambda job: job[1][1])]
               if args.interleave else list(todo.values()))
    for batch in batches:
        with ProcessPoolExecutor(max_workers=args.workers) as pool:
            desc = "variants" if args.interleave else (batch[0][0] if batch else "")
            for (name, _), row in tqdm(zip(batch, pool.map(_run, [job for _, job in batch])), total=len(batch),
                                       desc=desc, unit="fit"):
                run = runs[name]
                run["rows"].append(row)
                run["rows"].sort(key=lambda r: r["index"])
                run["summary"] = summary(run["rows"])
                atomic_write_json(args.json, report)  # after every sample: a crash loses at most one
    print(json.dumps({name: run.get("summary") for name, run in runs.items()}, indent=2))


if __name__ == "__main__":
    main()
