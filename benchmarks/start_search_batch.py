"""The start search's short refinements as one batch against one start after another.

For each sample, ``hybrid``'s start search (:func:`sft.pipeline.starts.best_start`) runs over the
starts ``hybrid`` builds when it tries others (DeformNet's prediction and the fold candidates from
the texture matches), once with ``search.batch=True`` (one render of every start per evaluation,
each start with its own L-BFGS line search) and once with ``batch=False``, in alternating order
(ABBA over the samples) in one process, so both share the machine's state. Records, per sample,
the chosen start of each, whether every score agrees, and both times; the summary gives the
agreement count, the median times and the median ratio of batched to sequential time. Resumes:
samples already in the JSON are not run again.

    python benchmarks/start_search_batch.py --protocol folds --limit 20 --threads 1 \\
        --json benchmarks/results/start_search_batch_folds20_one_thread.json
"""

from __future__ import annotations

import json
import os
import time

import numpy as np
from _report import open_report, sample_parser, sample_split


def summary(rows: list[dict]) -> dict:
    """Agreement of the two searches and their times over ``rows``."""
    def worst(key: str) -> float:
        out = 0.0
        for r in rows:
            b, s = r["batched"][key], r["sequential"][key]
            pairs = zip(b, s) if key == "initial" else ((b[n], s[n]) for n in s if n in b)
            out = max([out] + [abs(x - y) / max(abs(y), 1e-12) for x, y in pairs])
        return out

    return {
        "samples": len(rows),
        "same_choice": sum(r["same_choice"] for r in rows),
        "same_scores": sum(r["same_scores"] for r in rows),
        "initial_scores_max_relative_difference": worst("initial"),
        "short_scores_max_relative_difference": worst("short"),
        "batched_seconds_median": float(np.median([r["batched"]["seconds"] for r in rows])),
        "sequential_seconds_median": float(np.median([r["sequential"]["seconds"] for r in rows])),
        "ratio_median": float(np.median([r["ratio"] for r in rows])),
        "ratio_of_totals": sum(r["batched"]["seconds"] for r in rows) / sum(r["sequential"]["seconds"] for r in rows),
        "samples_where_hybrid_searches": sum(r["hybrid_searches"] for r in rows),
    }


def main() -> None:
    args = sample_parser(__doc__, protocol="folds", limit=20, threads=1).parse_args()
    os.environ["OMP_NUM_THREADS"] = str(args.threads)
    import torch

    torch.set_num_threads(args.threads)
    from tqdm import tqdm

    from sft.classical.folds import landmark_inliers
    from sft.classical.matching import texture_matches
    from sft.io import atomic_write_json
    from sft.pipeline.hybrid import HybridSettings, _network_start, _other_starts
    from sft.pipeline.starts import best_start

    settings = HybridSettings()
    split = sample_split(args)
    report, rows, done = open_report(
        args.json, f"python benchmarks/start_search_batch.py --protocol {args.protocol} --limit {args.limit} "
                   f"--threads {args.threads} --json {args.json}",
        protocol=args.protocol, threads=args.threads,
        settings={"refine": settings.refine.to_dict(), "search": settings.search.to_dict()})
    for index in tqdm([i for i in range(args.limit) if i not in done], desc=args.protocol, unit="sample"):
        obs, template = split.observation(index), split.template_at(index)
        start, first, _ = _network_start(obs, template, settings)
        matches = texture_matches(obs, template, settings.matching)
        with_depth = int(matches.has_depth.sum())
        agree = landmark_inliers(start.vertices, matches, template, 0.05 * template.shorter_side)
        candidates = _other_starts(obs, template, settings, first, start.vertices, matches, folds=True, classical=False)
        starts = [v for _, v in candidates]
        row = {"index": index, "starts": len(starts), "hybrid_searches": agree < settings.agreement * with_depth}
        order = (True, False) if index % 2 == 0 else (False, True)
        for batch in order:
            t0 = time.perf_counter()
            k, initial, short = best_start(obs, template, starts, refine_settings=settings.refine,
                                           search=settings.search.replace(batch=batch), matches=matches)
            row["batched" if batch else "sequential"] = {
                "seconds": time.perf_counter() - t0, "chosen": candidates[k][0], "initial": initial,
                "short": {candidates[a][0]: b for a, b in short.items()}}
        b, s = row["batched"], row["sequential"]
        row["same_choice"] = b["chosen"] == s["chosen"]
        row["same_scores"] = bool(np.allclose(b["initial"], s["initial"], rtol=1e-5)
                                  and set(b["short"]) == set(s["short"])
                                  and np.allclose([b["short"][n] for n in s["short"]], list(s["short"].values()), rtol=1e-4))
        row["ratio"] = b["seconds"] / s["seconds"]
        rows.append(row)
        rows.sort(key=lambda r: r["index"])
        report["rows"] = rows
        report["summary"] = summary(rows)
        atomic_write_json(args.json, report)  # after every sample: a crash loses at most one
    report["summary"] = summary(rows)  # also when every sample was there already
    atomic_write_json(args.json, report)
    print(json.dumps(report["summary"], indent=2))


if __name__ == "__main__":
    main()
