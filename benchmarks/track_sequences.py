"""The tracker on a few chosen sequences under other settings: error, spread and jitter per sequence.

A quick look before a full ``sft bench`` run: each of ``--sequences`` of a sequence protocol is
tracked from its first frame, as ``sft bench`` tracks it (:mod:`sft.eval.track`), with the default :class:`sft.pipeline.track.TrackSettings` and with
each ``--variant`` (comma-separated ``KEY=VALUE`` overrides of it, values as JSON, e.g.
``still=0,gauss_newton.temporal=1.0``). Per sequence and variant: the mean and largest frame
error, the p95 frame error over the median (:func:`sft.eval.track.error_spread`) and the jitter
against the truth's (:func:`sft.eval.track.jitter`); per variant the mean error over every frame,
the sequences above 3x and 1.5x, and the median milliseconds of the refined frames (wall time in
this process, indicative only). Errors are mean vertex errors in template units.

    OMP_NUM_THREADS=1 python benchmarks/track_sequences.py --protocol track-folds --sequences 5,16,25 \\
        --variant still=0 --variant still=0,gauss_newton.temporal=5.0 --json /tmp/track-sequences.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np


def run_variant(split_dir: str, sequences: list[int], overrides: list[str]) -> dict:
    from sft.eval.track import _SequenceRunner
    from sft.pipeline.track import TrackSettings

    settings = TrackSettings().override(overrides) if overrides else TrackSettings()
    runner = _SequenceRunner(split_dir, settings.to_dict(), {}, every=1)  # what sft bench runs per sequence
    rows, errors, ms = {}, [], []
    for i in sequences:
        record = runner(i)
        errs = [f["error"] for f in record["frames"]]
        rows[i] = {"mean_error": float(np.mean(errs)), "max_error": float(np.max(errs)),
                   "p95_over_median": record["p95_over_median"],
                   "jitter_ratio": record["jitter"] / max(record["jitter_truth"], 1e-12)}
        errors += errs
        ms += [1000.0 * f["seconds"] for f in record["frames"]
               if f["frame"] > 0 and not (f["reinitialised"] or f["still"] or f["settled"])]
        print(i, json.dumps({k: round(v, 4) for k, v in rows[i].items()}), flush=True)
    return {"overrides": overrides, "mean_error": float(np.mean(errors)),
            "sequences_p95_over_median_above_3": sum(r["p95_over_median"] > 3 for r in rows.values()),
            "sequences_jitter_above_1.5": sum(r["jitter_ratio"] > 1.5 for r in rows.values()),
            "ms_per_refined_frame_median": float(np.median(ms)) if ms else None, "sequences": rows}


def main() -> None:
    import torch

    from sft.eval.protocols import get_protocol, protocol_data
    from sft.io import atomic_write_json

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--protocol", default="track-folds")
    ap.add_argument("--sequences", default="0,1,2,3,4", help="comma-separated sequence indices")
    ap.add_argument("--variant", action="append", default=[], help="comma-separated KEY=VALUE overrides (repeatable)")
    ap.add_argument("--data", default=os.environ.get("SFT_DATA"))
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    sequences = [int(s) for s in a.sequences.split(",")]
    split_dir = str(protocol_data(get_protocol(a.protocol), a.data, limit=max(sequences) + 1))
    variants = [[]] + [[kv for kv in v.split(",") if kv] for v in a.variant]
    out = {"what": "the tracker on chosen sequences under other settings (see benchmarks/track_sequences.py)",
           "protocol": a.protocol, "sequences": sequences, "threads": torch.get_num_threads(),
           "machine": platform.processor() or platform.machine(), "runs": []}
    for overrides in variants:
        run = run_variant(split_dir, sequences, overrides)
        print("variant", overrides or "default", json.dumps({k: v for k, v in run.items() if k != "sequences"}), flush=True)
        out["runs"].append(run)
    out["command"] = "python benchmarks/track_sequences.py " + " ".join(os.sys.argv[1:])
    if a.json:
        atomic_write_json(a.json, out)


if __name__ == "__main__":
    main()
