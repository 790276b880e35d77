"""The tracker's repair of poorly scored frames (`TrackSettings.repair`) against none.

Each sequence is tracked with the repair (the default). Only where some tracked estimate failed
the quality thresholds can the repair change anything, so only those sequences are tracked again
without it (with one torch thread the two runs are identical up to that frame). Writes the
per-sequence errors, jitter and p95 / median frame error of both, and their summary over all the
sequences (an unaffected sequence counts the same in both).

    OMP_NUM_THREADS=1 python benchmarks/track_repair.py --protocol track-folds --limit 50 --workers 2 \
        --data /tmp/sft-data --json benchmarks/results/track_repair_folds_first50_one_thread.json

A run stopped part way goes on from the sequences its `--json` file already holds.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np


def _kinds(results) -> str:
    """One letter a frame: R re-initialised, F repaired, S settled, . still, r rested, m tracked."""
    def kind(info):
        if info["reinitialised"]:
            return "R"
        if info.get("repaired"):
            return "F"
        if info["settled"]:
            return "S"
        return "." if info["still"] else ("r" if info["rested"] else "m")
    return "".join(kind(r.info) for r in results)


def _run(split, index: int, repair: bool) -> dict:
    import torch

    from sft.eval.track import error_spread, jitter
    from sft.pipeline.track import TrackSettings, track

    frames = split.sequence(index)
    truth = split.sequence_verts(index)
    start = time.perf_counter()
    results = list(track(frames, split.template_at(index), TrackSettings(repair=repair)))
    est = torch.stack([r.vertices for r in results])
    err = (est - truth).norm(dim=-1).mean(-1).numpy()
    return {"error": float(err.mean()), "errors": [float(e) for e in err],
            "jitter_ratio": jitter(est) / max(jitter(truth), 1e-12),
            "p95_over_median": error_spread(err),
            "kinds": _kinds(results), "seconds": time.perf_counter() - start,
            "failed_frames": [r.info["frame"] for r in results
                              if r.info.get("tracked_quality") and r.info["tracked_quality"]["quality"] != "good"]}


def _sequence(args) -> dict:
    folder, index = args
    import torch

    from sft.data import load_split

    torch.set_num_threads(1)
    split = load_split(folder, allow_incomplete=True)
    with_repair = _run(split, index, True)
    without = _run(split, index, False) if with_repair["failed_frames"] else None
    return {"sequence": index, "repair": with_repair, "no_repair": without}


def _summary(records: list[dict]) -> dict:
    def side(key):
        runs = [r[key] or r["repair"] for r in records]  # unaffected: the same run
        return {"error": float(np.mean([x["error"] for x in runs])),
                "jitter_ratio_mean": float(np.mean([x["jitter_ratio"] for x in runs])),
                "sequences_jitter_above_1.5": sum(x["jitter_ratio"] > 1.5 for x in runs),
                "p95_over_median_mean": float(np.mean([x["p95_over_median"] for x in runs])),
                "sequences_p95_over_median_above_3": sum(x["p95_over_median"] > 3 for x in runs),
                "reinitialised_frames": sum(x["kinds"][1:].count("R") for x in runs),
                "repaired_frames": sum(x["kinds"].count("F") for x in runs)}
    affected = [r["sequence"] for r in records if r["no_repair"]]
    return {"sequences": len(records), "affected_sequences": affected, "repair": side("repair"),
            "no_repair": side("no_repair"),
            "affected": {str(r["sequence"]): {"repair": r["repair"]["error"], "no_repair": r["no_repair"]["error"]}
                         for r in records if r["no_repair"]}}


def main() -> None:
    from concurrent.futures import ProcessPoolExecutor

    from tqdm import tqdm

    from sft.io import atomic_write_json

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--protocol", default="track-folds")
    p.add_argument("--data", default="/tmp/sft-data")
    p.add_argument("--limit", type=int, default=50)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--json", required=True)
    a = p.parse_args()
    folder = str(Path(a.data) / f"bench-{a.protocol}" / "test")
    out = Path(a.json)
    records = json.loads(out.read_text())["records"] if out.is_file() else []
    done = {r["sequence"] for r in records}
    todo = [(folder, i) for i in range(a.limit) if i not in done]

    def save():
        records.sort(key=lambda r: r["sequence"])
        atomic_write_json(out, {"protocol": a.protocol, "data": folder, "threads": "one torch thread per process",
                                "workers": a.workers, "command": "python benchmarks/track_repair.py " + " ".join(
                                    f"--{k.replace('_', '-')} {v}" for k, v in vars(a).items()),
                                "summary": _summary(records), "records": records})

    with ProcessPoolExecutor(a.workers) as pool:
        for record in tqdm(pool.map(_sequence, todo), total=len(todo), unit="sequence"):
            records.append(record)
            save()
    save()
    print(json.dumps(_summary(records), indent=1))


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    main()
