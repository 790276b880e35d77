"""The ``sensor`` protocol (sft.eval.sensor): samples seen through the simulated depth camera and the
raw-camera path, the truth moved into the prepared frame, and each error against the exact one."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import sft
from sft.data import generate_split, load_split
from sft.errors import InputError
from sft.eval.bench import run_bench
from sft.eval.protocols import get_protocol
from sft.eval.sensor import SensorProtocol, sensor_camera, sensor_observation


@pytest.fixture(scope="module")
def split(tmp_path_factory):
    out = tmp_path_factory.mktemp("sensor-data")
    generate_split(out, split="test", count=2, image_size=(64, 64), workers=1, seed=0, progress=False)
    return out / "test"


def test_sensor_camera_keeps_the_pose_and_the_vertical_view():
    cam = sft.Camera.look_at(eye=(0.5, -6.0, 8.0), target=(0.0, 0.0, 0.0), width=128, height=128, fov_deg=40.0)
    wide = sensor_camera(cam, 640, 480)
    assert (wide.width, wide.height) == (640, 480)
    torch.testing.assert_close(wide.world_to_camera, cam.world_to_camera)
    fy = lambda c: 2 * math.degrees(math.atan(c.height / (2 * float(c.intrinsics[0, 1, 1]))))  # noqa: E731
    assert fy(wide) == pytest.approx(fy(cam), rel=1e-6)


def test_sensor_settings_are_checked():
    with pytest.raises(InputError, match="sensor.width"):
        SensorProtocol(width=32)
    assert SensorProtocol.from_dict(get_protocol("sensor").sensor) == SensorProtocol()


def test_truth_lands_on_the_prepared_mask(split):
    split = load_split(split)
    """The truth moved into the prepared frame, rendered with the prepared camera, covers the cloth
    mask the preparation found (IoU >= 0.9): the frames agree."""
    from sft.render.raycast import render_template

    obs, truth, info = sensor_observation(split, 0, {"width": 320, "height": 240, "noise": False, "distractor": False})
    assert "preparation" in info and truth.shape == split.verts(0).shape
    drawn = render_template(split.template, obs.camera, truth).mask[0, 0]
    mask = obs.mask[0]
    iou = float((drawn & mask).sum() / (drawn | mask).sum())
    assert iou >= 0.9
    # distances are kept: the truth's edge lengths are the sample's
    e = split.template.edges
    np.testing.assert_allclose((truth[e[:, 0]] - truth[e[:, 1]]).norm(dim=-1),
                               (split.verts(0)[e[:, 0]] - split.verts(0)[e[:, 1]]).norm(dim=-1), atol=1e-4)


def test_bench_records_the_exact_error_beside(split, tmp_path):
    proto = get_protocol("sensor").to_dict()
    proto["sensor"] = {**proto["sensor"], "width": 320, "height": 240}
    summary = run_bench(split, methods=["template"], out=tmp_path / "b", limit=2, protocol=proto, hausdorff=False,
                        progress=False)
    m = summary["methods"]["template"]
    assert m["succeeded"] == 2 and m["ratio_to_exact"]["n"] == 2
    r = m["ratio_to_exact"]
    assert r["ratio"] == pytest.approx(r["sensor"] / r["exact"])
    assert m["metrics"]["exact_mean_vertex_error"]["mean"] == pytest.approx(r["exact"])
