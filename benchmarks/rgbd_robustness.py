"""Robustness of the raw RGB-D pipeline: mean vertex error under sensor perturbations, each against
the exact observation of the same samples and against the clean sensor frame.

Each of the first ``--samples`` `paper` test samples is rendered through the simulated sensor
(:mod:`sft.rgbd.sensor`) at 256 x 256 with a table, as a 0.4 x 0.6 m towel, then prepared
(:func:`sft.rgbd.prepare.prepare_rgbd`: cleaning, the registration check, table plane, cloth mask,
world frame, crop, the focal-length check) with the scale known (0.1 m per unit) and fitted. Conditions:

- ``exact``: the sample's exact observation (the training renderer's images, its mask and pose),
  fitted directly: what the method makes without a camera in between;
- ``clean``: no sensor effects (exact depth to the millimetre), no distractor;
- ``noise``: the default sensor model (depth noise 2 mm at 1 m growing with z^2, millimetre
  quantization, holes at grazing angles, flying pixels, colour noise);
- ``missing``: 10% of the valid depth dropped in blobs;
- ``intrinsics``: the focal length given to the pipeline is off by 2 degrees of field of view;
- ``extrinsics``: depth seen from a camera turned 2 degrees from the colour camera while the
  depth-to-colour transform given is the identity (a misregistration of 2 degrees);
- ``distractor``: a 8 x 8 x 10 cm box beside the cloth.
- ``unmasked``: a posed observation folder's worth without ``mask.png`` (the sample's own
  128 x 128 camera and pose, the default sensor model, the table and the box in view), as
  ``sft fit OBS_DIR`` fits it: the depth cleaned, the cloth found on the table plane
  (:mod:`sft.rgbd.posed`);
- ``unmasked_uncleaned``: the same with ``sft fit OBS_DIR --no-clean`` (the depth as the sensor gave it).

Errors are in template units (the report's 4 x 6 cloth), compared in the camera frame. Resumes
from ``OUT/records.jsonl``.

    OMP_NUM_THREADS=1 python benchmarks/rgbd_robustness.py --samples 20 --methods arap-icp,hybrid --workers 2 --out /tmp/robust
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import torch

CONDITIONS = ("exact", "clean", "noise", "missing", "intrinsics", "extrinsics", "distractor", "unmasked",
              "unmasked_uncleaned")
MPU = 0.1
SIZE = 256


def _rotation(axis: np.ndarray, degrees: float) -> np.ndarray:
    import cv2

    axis = axis / np.linalg.norm(axis)
    return cv2.Rodrigues(axis * math.radians(degrees))[0]


def make_frame(split, index: int, condition: str):
    """(RGBD frame, truth verts in the camera frame, metres) of one sample under one condition."""
    from sft.camera import Camera
    from sft.rgbd.io import RGBD
    from sft.rgbd.sensor import SensorModel, render_sensor_view

    cam = split.camera(index)
    k = cam.intrinsics[0].clone()
    k[:2] *= SIZE / cam.width
    k[0, 2], k[1, 2] = (SIZE - 1) / 2.0, (SIZE - 1) / 2.0
    camera = Camera(k, cam.world_to_camera, width=SIZE, height=SIZE)
    clean = SensorModel(noise_at_1m=0.0, grazing_cos=0.0, flying_pixels=0.0, missing=0.0, rgb_noise=0.0)
    sensor = {"noise": SensorModel(), "missing": SensorModel(noise_at_1m=0.0, grazing_cos=0.0, flying_pixels=0.0,
                                                            missing=0.1, rgb_noise=0.0)}.get(condition, clean)
    verts = split.verts(index)
    view = render_sensor_view(split.template, verts, camera, metres_per_unit=MPU, sensor=sensor,
                              distractor=condition == "distractor", seed=index)
    depth = view.depth.astype(np.float32) / view.depth_scale
    if condition == "extrinsics":
        rng = np.random.default_rng(index)
        w2c = camera.world_to_camera[0].double().numpy().copy()
        turn = _rotation(np.array([*rng.normal(size=2), 0.0]), 2.0)  # about an axis across the view
        w2c[:3, :3], w2c[:3, 3] = turn @ w2c[:3, :3], turn @ w2c[:3, 3]
        other = render_sensor_view(split.template, verts, Camera(k, torch.from_numpy(w2c).float(), width=SIZE, height=SIZE),
                                   metres_per_unit=MPU, sensor=sensor, distractor=False, seed=index)
        depth = other.depth.astype(np.float32) / other.depth_scale
    given = k.clone()
    if condition == "intrinsics":
        fov = 2 * math.atan(SIZE / 2 / float(k[0, 0]))
        f_wrong = SIZE / 2 / math.tan((fov + math.radians(2.0)) / 2)
        given[0, 0] = given[1, 1] = f_wrong
    frame = RGBD(rgb=view.rgb, depth=depth, camera=Camera(given, None, width=SIZE, height=SIZE))
    w2c_m = view.world_to_camera
    truth_cam = view.cloth_verts @ w2c_m[:3, :3].T + w2c_m[:3, 3]
    return frame, truth_cam


_STATE: dict = {}


def unmasked_observation(split, index: int, clean: bool = True):
    """(observation without a mask, its true vertices in its world frame): the sample's camera and
    pose, seen by the default sensor with the table and the box, the cloth then found on the table
    (the depth cleaned first when ``clean``)."""
    from sft.observation import Observation
    from sft.rgbd.posed import masked_posed_observation
    from sft.rgbd.sensor import SensorModel, render_sensor_view

    cam = split.camera(index)
    view = render_sensor_view(split.template, split.verts(index), cam, metres_per_unit=MPU, sensor=SensorModel(),
                              distractor=True, seed=index)
    depth = torch.from_numpy(view.depth.astype(np.float32) / view.depth_scale / MPU)[None]
    rgb = torch.from_numpy(view.rgb).permute(2, 0, 1).float() / 255.0
    obs, _ = masked_posed_observation(Observation.from_images(rgb, depth, cam), split.template, clean=clean)
    return obs, split.verts(index).double()


def _init(data: str, assignments: tuple = (), prepare: tuple = ()) -> None:
    torch.set_num_threads(1)
    import sft.pipeline.registry  # noqa: F401  (registers the methods)
    from sft.data import load_split
    from sft.settings import parse_assignments

    _STATE["split"] = load_split(data, allow_incomplete=True)
    _STATE["assignments"] = list(assignments)
    _STATE["prepare"] = parse_assignments(prepare)


def run_one(job) -> dict:
    index, condition, method = job
    from sft.pipeline.registry import fit, method_settings
    from sft.rgbd.prepare import prepare_rgbd

    split = _STATE["split"]
    t0 = time.perf_counter()
    record = {"index": index, "condition": condition, "method": method}
    settings = method_settings(method, None)
    if _STATE.get("assignments"):
        settings = settings.override(_STATE["assignments"])
    try:
        if condition in ("unmasked", "unmasked_uncleaned"):
            obs, truth = unmasked_observation(split, index, clean=condition == "unmasked")
            result = fit(obs, split.template, method=method, settings=settings)
            err = float((result.vertices.detach().double() - truth).norm(dim=-1).mean())
        elif condition == "exact":
            obs = split.observation(index)
            result = fit(obs, split.template, method=method, settings=settings)
            w2c = obs.camera.world_to_camera[0].double()
            est = result.vertices.detach().double() @ w2c[:3, :3].T + w2c[:3, 3]
            truth = split.verts(index).double() @ w2c[:3, :3].T + w2c[:3, 3]
            err = float((est - truth).norm(dim=-1).mean())
        else:
            frame, truth = make_frame(split, index, condition)
            prepared = prepare_rgbd(frame, split.template, metres_per_unit=MPU, **_STATE.get("prepare", {}))
            result = fit(prepared.observation, split.template, method=method, settings=settings)
            w2c = prepared.observation.camera.world_to_camera[0].double()
            est = result.vertices.detach().double() @ w2c[:3, :3].T + w2c[:3, 3]  # template units, camera frame
            err = float((est * MPU - torch.from_numpy(truth)).norm(dim=-1).mean()) / MPU
        record.update(success=bool(result.success), mean_vertex_error=err)
    except ValueError as exc:  # the pipeline refused the frame: counted as a failure
        record.update(success=False, error=str(exc))
    record["seconds"] = time.perf_counter() - t0
    return record


def figure(summary: dict, methods: list[str], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sft.eval.figures import save_figure

    fig, ax = plt.subplots(figsize=(8, 3.8))
    width = 0.8 / len(methods)
    for j, m in enumerate(methods):
        conditions = [c for c in CONDITIONS if c in summary[m]]
        means = [summary[m][c]["mean"] for c in conditions]
        ax.bar(np.arange(len(conditions)) + j * width, means, width, label=m)
        ax.axhline(1.5 * summary[m]["exact"]["mean"], color=f"C{j}", linestyle="--", linewidth=0.8)
    ax.set_xticks(np.arange(len(conditions)) + width * (len(methods) - 1) / 2, conditions, rotation=25, ha="right")
    ax.set_ylabel("mean vertex error (template units)")
    ax.set_title("Raw RGB-D pipeline under perturbations (dashed: 1.5 x exact)")
    ax.legend()
    fig.tight_layout()
    save_figure(fig, path)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--samples", type=int, default=20)
    parser.add_argument("--methods", default="arap-icp,hybrid")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--set", dest="assignments", action="append", default=[], metavar="KEY=VALUE",
                        help="override a setting of every method (as `sft fit --set`), e.g. refine.robust.kind=huber")
    parser.add_argument("--prepare", dest="prepare", action="append", default=[], metavar="KEY=VALUE",
                        help="a keyword argument of sft.rgbd.prepare.prepare_rgbd, e.g. min_focal_change=0.025")
    parser.add_argument("--conditions", default=",".join(CONDITIONS), help="comma-separated; 'exact' and 'clean' always run")
    parser.add_argument("--data", default=None, help="root of the paper protocol's data (made if missing)")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--json", type=Path, default=Path(__file__).parent / "results" / "rgbd_robustness.json")
    parser.add_argument("--figure", type=Path, default=Path(__file__).parents[1] / "docs" / "results" / "robustness.png")
    args = parser.parse_args()
    from multiprocessing import get_context

    from tqdm import tqdm

    from sft.eval.protocols import get_protocol, protocol_data
    from sft.versions import library_versions
    from sft.io import atomic_write_json

    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    wanted = {c.strip() for c in args.conditions.split(",") if c.strip()} | {"exact", "clean"}
    unknown = wanted - set(CONDITIONS)
    if unknown:
        parser.error(f"unknown conditions {sorted(unknown)}; known: {', '.join(CONDITIONS)}")
    conditions = [c for c in CONDITIONS if c in wanted]
    data = str(protocol_data(get_protocol("paper"), args.data, limit=args.samples))
    args.out.mkdir(parents=True, exist_ok=True)
    log = args.out / "records.jsonl"
    records = [json.loads(line) for line in log.read_text().splitlines() if line.strip()] if log.exists() else []
    done = {(r["index"], r["condition"], r["method"]) for r in records}
    jobs = [(i, c, m) for i in range(args.samples) for c in conditions for m in methods if (i, c, m) not in done]
    with get_context("spawn").Pool(args.workers, initializer=_init, initargs=(data, tuple(args.assignments), tuple(args.prepare))) as pool, log.open("a") as fh:
        for record in tqdm(pool.imap_unordered(run_one, jobs), total=len(jobs), desc="robustness"):
            fh.write(json.dumps(record) + "\n")
            fh.flush()
            os.fsync(fh.fileno())
            records.append(record)
    summary: dict = {}
    for m in methods:
        summary[m] = {}
        for c in conditions:
            rs = [r for r in records if r["method"] == m and r["condition"] == c and r["index"] < args.samples]
            errs = np.array([r["mean_vertex_error"] for r in rs if r.get("success")])
            summary[m][c] = {"mean": float(errs.mean()) if errs.size else math.nan, "std": float(errs.std()) if errs.size else math.nan,
                             "succeeded": int(errs.size), "samples": len(rs),
                             "seconds_per_sample": float(np.mean([r["seconds"] for r in rs])) if rs else math.nan,
                             "errors": sorted({r["error"] for r in rs if "error" in r})[:3]}
        for c in conditions:
            ratio = summary[m][c]["mean"] / summary[m]["exact"]["mean"]
            summary[m][c]["ratio_to_exact"] = ratio
            summary[m][c]["ratio_to_clean"] = summary[m][c]["mean"] / summary[m]["clean"]["mean"]
            summary[m][c]["within_50_percent_of_exact"] = bool(ratio <= 1.5)
    report = {"command": f"OMP_NUM_THREADS=1 python benchmarks/rgbd_robustness.py --samples {args.samples} --methods {args.methods} "
                         f"--workers {args.workers} --conditions {','.join(conditions)}"
                         + "".join(f" --set {a}" for a in args.assignments)
                         + "".join(f" --prepare {a}" for a in args.prepare) + f" --out {args.out}",
              "assignments": args.assignments, "prepare": args.prepare,
              "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "workers": args.workers, "torch_threads": 1},
              "versions": library_versions(), "samples": args.samples, "image_size": SIZE, "metres_per_unit": MPU,
              "conditions": conditions, "methods": summary}
    atomic_write_json(args.json, report)
    figure(summary, methods, args.figure)
    for m in methods:
        print(m, {c: f"{summary[m][c]['mean']:.3f} (x{summary[m][c]['ratio_to_exact']:.2f} exact, "
                     f"{summary[m][c]['succeeded']}/{summary[m][c]['samples']})" for c in conditions})


if __name__ == "__main__":
    main()
