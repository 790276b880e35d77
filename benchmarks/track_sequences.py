"""The tracker on a few chosen sequences under other settings: error, spread and jitter per sequence.

A quick look before a full ``sft bench`` run: each of ``--sequences`` of a sequence protocol is
tracked from its first frame with the default :class:`sft.pipeline.track.TrackSettings` and with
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


def run_variant(split, sequences: list[int], overrides: list[str]) -> dict:
    import torch

    from sft.eval.metrics import vertex_errors
    from sft.eval.track import error_spread, jitter
    from sft.pipeline.track import TrackSettings, track

    settings = TrackSettings().override(overrides) if overrides else TrackSettings()
    rows, errors, ms = {}, [], []
    for i in sequences:
        truth, estimates, errs = split.sequence_verts(i), [], []
        for k, result in enumerate(track(split.sequence(i), split.template_at(i), settings)):
            errs.append(float(vertex_errors(result.vertices, truth[k]).mean()))
            estimates.append(result.vertices)
            info = result.info
            if k > 0 and not (info["reinitialised"] or info.get("still") or info.get("settled")):
                ms.append(1000.0 * info["seconds"])
        rows[i] = {"mean_error": float(np.mean(errs)), "max_error": float(np.max(errs)),
                   "p95_over_median": error_spread(errs),
                   "jitter_ratio": jitter(torch.stack(estimates)) / max(jitter(truth), 1e-12)}
        errors += errs
        print(i, json.dumps({k: round(v, 4) for k, v in rows[i].items()}), flush=True)
    return {"overrides": overrides, "mean_error": float(np.mean(errors)),
            "sequences_p95_over_median_above_3": sum(r["p95_over_median"] > 3 for r in rows.values()),
            "sequences_jitter_above_1.5": sum(r["jitter_ratio"] > 1.5 for r in rows.values()),
            "ms_per_refined_frame_median": float(np.median(ms)) if ms else None, "sequences": rows}


def main() -> None:
    import torch

    from sft.data import load_split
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
    split = load_split(protocol_data(get_protocol(a.protocol), a.data, limit=max(sequences) + 1), allow_incomplete=True)
    variants = [[]] + [[kv for kv in v.split(",") if kv] for v in a.variant]
    out = {"what": "the tracker on chosen sequences under other settings (see benchmarks/track_sequences.py)",
           "protocol": a.protocol, "sequences": sequences, "threads": torch.get_num_threads(),
           "machine": platform.processor() or platform.machine(), "runs": []}
    for overrides in variants:
        run = run_variant(split, sequences, overrides)
        print("variant", overrides or "default", json.dumps({k: v for k, v in run.items() if k != "sequences"}), flush=True)
        out["runs"].append(run)
    out["command"] = "python benchmarks/track_sequences.py " + " ".join(os.sys.argv[1:])
    if a.json:
        atomic_write_json(a.json, out)


if __name__ == "__main__":
    main()
