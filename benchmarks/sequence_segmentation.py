"""A camera sequence's later frames segmented at other resolutions: time against mask accuracy.

Each of the first ``--sequences`` sequences of a sequence protocol (default ``track-paper``) is
written through the simulated sensor as a camera's files (640 x 480, as
``benchmarks/track_sensor.py`` does; the sensor's labels give the true cloth mask). Its first frame
is prepared as ``sft track`` prepares it; every ``--every``-th later frame is then prepared with
that camera (:func:`sft.rgbd.sequence.prepare_like`, the previous prepared frame's mask as the
region to look in) at each ``--resolutions`` value of
:attr:`sft.rgbd.sequence.PrepareSettings.segmentation_resolution`, the values interleaved frame by
frame so that the machine's load falls on all alike. Per value: the milliseconds of the
preparation (median), the IoU of the full-size mask with the labels' cloth, and the IoU of the
working observation's mask with the one prepared at the camera's own resolution.

    OMP_NUM_THREADS=1 python benchmarks/sequence_segmentation.py --sequences 2 \\
        --json benchmarks/results/sequence_segmentation_resolution.json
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


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max(int((a | b).sum()), 1))


def main() -> None:
    import cv2
    import torch

    from sft.data import export_sequence, load_split
    from sft.data.sensor import SensorProtocol
    from sft.eval.protocols import get_protocol, protocol_data
    from sft.io import atomic_write_json
    from sft.rgbd.io import read_rgbd
    from sft.rgbd.sensor import LABELS
    from sft.rgbd.sequence import PrepareSettings, RawSequence, prepare_like, raw_sequence_files

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--protocol", default="track-paper")
    ap.add_argument("--sequences", type=int, default=2)
    ap.add_argument("--every", type=int, default=3)
    ap.add_argument("--resolutions", default="0,2,1", help="comma-separated segmentation_resolution values")
    ap.add_argument("--data", default=os.environ.get("SFT_DATA"))
    ap.add_argument("--work", type=Path, default=Path("/tmp/sequence-segmentation"))
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    resolutions = [float(r) for r in a.resolutions.split(",")]
    split_dir = protocol_data(get_protocol(a.protocol), a.data, limit=a.sequences)
    split = load_split(split_dir, allow_incomplete=True)
    rows = {r: [] for r in resolutions}
    for index in range(a.sequences):
        folder = a.work / f"camera{index}"
        shutil.rmtree(folder, ignore_errors=True)
        export_sequence(split_dir, index, folder, sensor=SensorProtocol(metres_per_unit=MPU))
        files = raw_sequence_files(folder)
        template = split.template_at(index)
        seq = RawSequence(files, template, PrepareSettings(metres_per_unit=MPU))
        seq.prepare(files[0])
        previous = seq.last[1].scene.mask
        for k in range(1, len(files), a.every):
            frame = read_rgbd(files[k].rgb, files[k].depth, files[k].intrinsics)
            labels = cv2.imread(str(files[k].depth.parent / "labels.png"), cv2.IMREAD_UNCHANGED) == LABELS["cloth"]
            made = {}
            for r in resolutions:
                start = time.perf_counter()
                made[r] = prepare_like(frame, template, seq.camera, previous=previous, segmentation_resolution=r)
                rows[r].append({"sequence": index, "frame": k, "ms": 1000.0 * (time.perf_counter() - start),
                                "iou_labels": _iou(made[r].scene.mask, labels)})
            reference = made[resolutions[0]].observation.mask[0].numpy()
            for r in resolutions:
                rows[r][-1]["iou_working_mask_with_first"] = _iou(made[r].observation.mask[0].numpy(), reference)
            previous = made[resolutions[0]].scene.mask
        shutil.rmtree(folder, ignore_errors=True)
    summary = {f"{r:g}": {"frames": len(rows[r]), "ms_median": float(np.median([x["ms"] for x in rows[r]])),
                          "iou_labels_mean": float(np.mean([x["iou_labels"] for x in rows[r]])),
                          "iou_labels_min": float(np.min([x["iou_labels"] for x in rows[r]])),
                          "iou_working_mask_with_first_mean": float(np.mean([x["iou_working_mask_with_first"] for x in rows[r]]))}
               for r in resolutions}
    print(json.dumps(summary, indent=1))
    if a.json:
        atomic_write_json(a.json, {
            "what": "a camera sequence's later frames prepared with other segmentation resolutions (see the script)",
            "protocol": a.protocol, "sequences": a.sequences, "every": a.every, "sensor": "640 x 480, 0.1 m per unit",
            "threads": torch.get_num_threads(), "machine": platform.processor() or platform.machine(),
            "command": "python benchmarks/sequence_segmentation.py " + " ".join(os.sys.argv[1:]),
            "summary": summary, "frames": {f"{r:g}": rows[r] for r in resolutions}})


if __name__ == "__main__":
    main()
