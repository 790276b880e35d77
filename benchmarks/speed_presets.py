"""`hybrid`'s speed presets side by side on the same samples: error, seconds, renders, memory.

Each sample is fitted with every preset (``fast``, ``default``, ``accurate``) and with ``rigid-icp``
(the speed reference) one after the other in the same process, so that the presets share the
machine's state and the time ratios are fair on a noisy machine. One process, ``--threads`` torch
threads (the speed targets are for one process with two threads). Writes per-sample rows and a
summary per preset: mean and median vertex error, median and p95 seconds, the ratio of each
preset's median time to ``accurate``'s and to ``rigid-icp``'s, renders per fit, and the process's
peak resident memory. Resumes: samples already in the JSON are not run again.

    python benchmarks/speed_presets.py --protocol paper --limit 50 --threads 2 \\
        --json benchmarks/results/speed_presets_paper50.json
"""

from __future__ import annotations

import json
import os
import resource
import time

import numpy as np
from _report import open_report, sample_parser, sample_split

PRESETS = ("fast", "default", "accurate")


def _fit(obs, template, truth, method: str, speed: str = "default") -> dict:
    import sft

    t0 = time.perf_counter()
    result = sft.fit(obs, template, method=method, speed=speed)
    seconds = time.perf_counter() - t0
    history = result.info.get("history") or []
    return {"mean_vertex_error": float((result.vertices - truth).norm(dim=-1).mean()), "seconds": seconds,
            "iterations": result.info.get("iterations"), "starts_tried": result.info.get("starts_tried", 1),
            "start": result.info.get("start"), "history_entries": len(history)}


def summary(rows: list[dict], name: str, reference: str = "accurate") -> dict:
    e = np.array([r[name]["mean_vertex_error"] for r in rows])
    t = np.array([r[name]["seconds"] for r in rows])
    icp = np.median([r["rigid-icp"]["seconds"] for r in rows])
    out = {"samples": len(rows), "mean_vertex_error": float(e.mean()), "median_vertex_error": float(np.median(e)),
           "max_vertex_error": float(e.max()), "seconds_median": float(np.median(t)),
           "seconds_p95": float(np.percentile(t, 95)), "seconds_mean": float(t.mean()),
           "time_ratio_to_rigid_icp": float(np.median(t) / icp)}
    if all(reference in r for r in rows):  # the reference preset ran beside it
        out[f"time_ratio_to_{reference}"] = float(np.median(t) / np.median([r[reference]["seconds"] for r in rows]))
    return {**out,
            "other_start_taken": int(sum(r[name]["start"] not in (None, "network") for r in rows))}


def main() -> None:
    parser = sample_parser(__doc__, protocol="paper", limit=50, threads=2)
    parser.add_argument("--presets", default=",".join(PRESETS),
                        help="comma-separated presets to run (all three by default; `accurate` takes most of the time)")
    args = parser.parse_args()
    presets = tuple(p for p in PRESETS if p in args.presets.split(","))
    if not presets or set(args.presets.split(",")) - set(PRESETS):
        raise SystemExit(f"--presets must name some of {', '.join(PRESETS)}, got {args.presets!r}")
    os.environ["OMP_NUM_THREADS"] = str(args.threads)
    import torch

    torch.set_num_threads(args.threads)
    from tqdm import tqdm

    from sft.io import atomic_write_json
    from sft.pipeline.registry import method_settings

    split = sample_split(args)
    report, rows, done = open_report(
        args.json, f"python benchmarks/speed_presets.py --protocol {args.protocol} --limit {args.limit} "
                   f"--threads {args.threads} --presets {','.join(presets)} --json {args.json}",
        protocol=args.protocol, threads=args.threads,
        presets={p: method_settings("hybrid", speed=p).to_dict() for p in presets})
    for index in tqdm([i for i in range(args.limit) if i not in done], desc=args.protocol, unit="sample"):
        obs, truth, template = split.observation(index), split.verts(index), split.template_at(index)
        row = {"index": index, "rigid-icp": _fit(obs, template, truth, "rigid-icp")}
        for preset in presets:
            row[preset] = _fit(obs, template, truth, "hybrid", preset)
        rows.append(row)
        rows.sort(key=lambda r: r["index"])
        report["rows"] = rows
        report["summary"] = {name: summary(rows, name) for name in presets + ("rigid-icp",)}
        report["peak_rss_mb"] = max(report.get("peak_rss_mb", 0.0), resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
        atomic_write_json(args.json, report)  # after every sample: a crash loses at most one
    print(json.dumps(report.get("summary"), indent=2))


if __name__ == "__main__":
    main()
