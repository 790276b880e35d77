"""Checking the focal length against the template's texture (sft.rgbd.focal), on simulated sensor
frames whose true focal length is known."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import sft
from sft.camera import Camera
from sft.examples._make import rolled_towel
from sft.rgbd.focal import estimate_focal_scale
from sft.rgbd.io import RGBD
from sft.rgbd.prepare import prepare_rgbd
from sft.rgbd.sensor import render_sensor_view

MPU = 0.1


@pytest.fixture(scope="module")
def template() -> sft.Template:
    return sft.Template.grid(4.0, 6.0, 21, 31)


@pytest.fixture(scope="module")
def view(template):
    cam = Camera.look_at(eye=(0.5, -5.0, 7.0), target=(0.0, 0.0, 0.0), width=256, height=256, fov_deg=50.0)
    return render_sensor_view(template, rolled_towel(template), cam, metres_per_unit=MPU, seed=5)


def _frame(view, focal_factor=1.0) -> RGBD:
    k = torch.from_numpy(view.intrinsics).float().clone()
    k[0, 0] *= focal_factor
    k[1, 1] *= focal_factor
    h, w = view.depth.shape
    return RGBD(rgb=view.rgb, depth=view.depth.astype(np.float32) / view.depth_scale, camera=Camera(k, None, width=w, height=h))


@pytest.mark.parametrize("factor", [1.0, 1 / 1.05, 1.05])
def test_the_focal_error_is_found(template, view, factor):
    prepared = prepare_rgbd(_frame(view, factor), template, metres_per_unit=MPU, calibrate_focal=False)
    est = estimate_focal_scale(prepared.observation, template)
    assert est["pairs"] >= 100
    # the scale that undoes the error, to 2%
    assert est["scale"] == pytest.approx(1.0 / factor, rel=0.02), est


def test_prepare_corrects_the_focal_length(template, view):
    true_f = float(view.intrinsics[0, 0])
    off = prepare_rgbd(_frame(view, 1 / 1.05), template, metres_per_unit=MPU)
    assert off.info["focal"]["applied"]
    assert off.info["focal"]["focal_px"][0] == pytest.approx(true_f, rel=0.02)
    right = prepare_rgbd(_frame(view), template, metres_per_unit=MPU)
    assert not right.info["focal"]["applied"] and "focal_px" not in right.info["focal"]
    # The corrected observation agrees with the one made with the true focal length.
    pts = lambda p: p.observation.camera.depth_to_points(p.observation.depth[None])[0][p.observation.mask[0]]  # noqa: E731
    assert float((pts(off).mean(0) - pts(right).mean(0)).norm()) < 0.05
    skipped = prepare_rgbd(_frame(view, 1 / 1.05), template, metres_per_unit=MPU, calibrate_focal=False)
    assert "focal" not in skipped.info


def test_a_plain_cloth_gives_no_estimate(template, view):
    prepared = prepare_rgbd(_frame(view), template, metres_per_unit=MPU, calibrate_focal=False)
    plain = sft.Template.grid(4.0, 6.0, 21, 31, texture="plain")  # nothing for SIFT to match
    est = estimate_focal_scale(prepared.observation, plain)
    assert est["scale"] is None and est["matches"] < 3


def test_bad_arguments(template, view):
    obs = prepare_rgbd(_frame(view), template, metres_per_unit=MPU, calibrate_focal=False).observation
    with pytest.raises(TypeError, match="sft.Observation"):
        estimate_focal_scale(_frame(view), template)
    with pytest.raises(ValueError, match="0 < low < 1 < high"):
        estimate_focal_scale(obs, template, search=(1.1, 1.2))
