"""Tracking what a depth camera gives: `sft track` on a camera's files against `sft track` on the
exact observations of the same sequences.

Each of the first ``--sequences`` sequences of a sequence protocol (default ``track-paper``) is
written twice (:func:`sft.data.export_sequence`): as exact observation folders, and through the
simulated sensor as a camera's files (640 x 480, the sample's pose, depth noise, quantisation,
holes, flying pixels, colour noise, a table and a box in view, no mask, no pose; 0.1 m per
template unit). Both are tracked by :func:`sft.pipeline.track_folder.track_folder` with the same
tracker settings. The camera's frames go through the raw-camera path (the first frame prepared as
`sft fit` prepares one, the later ones with its table frame, scale and crop; their segmentation's
resolution is ``--segmentation-resolution``, :class:`sft.rgbd.sequence.PrepareSettings`). Errors are mean
vertex errors in template units, each frame against its truth; the camera's in the camera frame.

Per sequence: mean error both ways and their ratio, the time per frame (median over the frames
refined, the still frames, the preparation alone), the re-initialised and still shares. Resumes
from ``OUT/sequences.jsonl``; writes ``--json``.

    OMP_NUM_THREADS=1 python benchmarks/track_sensor.py --sequences 10 --out /tmp/track-sensor \\
        --json benchmarks/results/track_sensor_paper.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np

MPU = 0.1


def _frame_stats(record: dict, errors: list[float]) -> dict:
    frames = record["frames"]
    refined = [f["seconds"] for f in frames[1:] if not f["reinitialised"] and "still" not in f["message"]]
    still = [f["seconds"] for f in frames[1:] if "still" in f["message"]]
    prep = [f["preparation"]["seconds"] for f in frames[1:] if f.get("preparation")]
    return {"mean_error": float(np.mean(errors)), "errors": [round(float(e), 5) for e in errors],
            "ms_refined_median": 1000 * float(np.median(refined)) if refined else None,
            "ms_still_median": 1000 * float(np.median(still)) if still else None,
            "ms_preparation_median": 1000 * float(np.median(prep)) if prep else None,
            "ms_first": 1000 * frames[0]["seconds"],
            "reinitialised_share": float(np.mean([f["reinitialised"] for f in frames[1:]])),
            "still_share": float(np.mean(["still" in f["message"] for f in frames[1:]]))}


def run_sequence(split_dir: Path, index: int, work: Path, segmentation_resolution: float = 0.0) -> dict:
    from sft.data import export_sequence, load_split
    from sft.data.sensor import SensorProtocol
    from sft.pipeline.track_folder import track_folder
    from sft.rgbd.sequence import PrepareSettings

    split = load_split(split_dir)
    template = split.template_at(index)
    truth = split.sequence_verts(index).numpy()
    exact, camera = work / f"exact{index}", work / f"camera{index}"
    shutil.rmtree(exact, ignore_errors=True)
    shutil.rmtree(camera, ignore_errors=True)
    export_sequence(split_dir, index, exact)
    export_sequence(split_dir, index, camera, sensor=SensorProtocol(metres_per_unit=MPU))
    out = {}
    t0 = time.perf_counter()
    track_folder(exact, work / f"track-exact{index}", template=template, overwrite=True, overlay=False, progress=False)
    verts = np.load(work / f"track-exact{index}" / "track.npz")["vertices"]
    rec = json.loads((work / f"track-exact{index}" / "result.json").read_text())
    out["exact"] = _frame_stats(rec, list(np.linalg.norm(verts - truth, axis=-1).mean(1)))
    out["exact"]["seconds"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    track_folder(camera, work / f"track-camera{index}", template=template, prepare=PrepareSettings(metres_per_unit=MPU, segmentation_resolution=segmentation_resolution),
                 overwrite=True, overlay=False, progress=False)
    rec = json.loads((work / f"track-camera{index}" / "result.json").read_text())
    errors = [f["truth"]["mean_vertex_error_m"] / MPU if f.get("truth") else float("nan") for f in rec["frames"]]
    out["camera"] = _frame_stats(rec, errors)
    out["camera"]["seconds"] = time.perf_counter() - t0
    out["ratio"] = out["camera"]["mean_error"] / out["exact"]["mean_error"]
    for d in (exact, camera):
        shutil.rmtree(d, ignore_errors=True)
    return {"index": index, **out}


def summarise(records: list[dict]) -> dict:
    def med(key, side):
        vals = [r[side][key] for r in records if r[side][key] is not None]
        return float(np.median(vals)) if vals else None

    exact = float(np.mean([e for r in records for e in r["exact"]["errors"]]))
    camera = float(np.nanmean([e for r in records for e in r["camera"]["errors"]]))
    return {"sequences": len(records), "frames": sum(len(r["exact"]["errors"]) for r in records),
            "mean_error_exact": exact, "mean_error_camera": camera, "ratio": camera / exact,
            "ratio_per_sequence": [round(r["ratio"], 3) for r in records],
            **{f"{side}_{k}": med(k, side) for side in ("exact", "camera")
               for k in ("ms_refined_median", "ms_still_median", "ms_preparation_median")},
            "camera_reinitialised_share": float(np.mean([r["camera"]["reinitialised_share"] for r in records])),
            "exact_reinitialised_share": float(np.mean([r["exact"]["reinitialised_share"] for r in records])),
            "camera_still_share": float(np.mean([r["camera"]["still_share"] for r in records])),
            "exact_still_share": float(np.mean([r["exact"]["still_share"] for r in records]))}


def main() -> None:
    import torch

    from sft.eval.protocols import get_protocol, protocol_data
    from sft.io import atomic_write_json
    from sft.versions import library_versions

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--protocol", default="track-paper")
    ap.add_argument("--sequences", type=int, default=10)
    ap.add_argument("--out", type=Path, default=Path("/tmp/track-sensor"))
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--segmentation-resolution", type=float, default=0.0,
                    help="PrepareSettings.segmentation_resolution of the camera's frames (0: the camera's own)")
    args = ap.parse_args()
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    split_dir = protocol_data(get_protocol(args.protocol), limit=args.sequences)
    args.out.mkdir(parents=True, exist_ok=True)
    log = args.out / "sequences.jsonl"
    records = [json.loads(line) for line in log.read_text().splitlines()] if log.is_file() else []
    done = {r["index"] for r in records}
    from tqdm import tqdm

    for index in tqdm([i for i in range(args.sequences) if i not in done], unit="sequence"):
        rec = run_sequence(split_dir, index, args.out, args.segmentation_resolution)
        records.append(rec)
        with log.open("a") as f:
            f.write(json.dumps(rec) + "\n")
    records.sort(key=lambda r: r["index"])
    summary = summarise(records)
    import sys

    from sft.eval.bench import _git_revision

    result = {"benchmark": "track_sensor", "git": _git_revision(), "command": " ".join(sys.argv), "protocol": args.protocol,
              "sensor": {"width": 640, "height": 480,
              "metres_per_unit": MPU, "noise": True, "distractor": True},
              "segmentation_resolution": args.segmentation_resolution,
              "threads": torch.get_num_threads(), "machine": platform.machine(), "versions": library_versions(),
              "summary": summary, "sequences": records}
    print(json.dumps(summary, indent=1))
    if args.json is not None:
        atomic_write_json(args.json, result)


if __name__ == "__main__":
    main()
