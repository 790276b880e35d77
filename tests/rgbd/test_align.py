"""Checking the depth-to-colour registration against the cloth (sft.rgbd.align), on simulated sensor
frames whose depth is seen from a camera turned against the colour camera by a known angle."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

import sft
from sft.camera import Camera
from sft.examples._make import rolled_towel
from sft.rgbd.align import align_depth_to_colour, estimate_depth_shift, shift_rotation
from sft.rgbd.clean import clean_depth
from sft.rgbd.io import RGBD, rotate_depth
from sft.rgbd.prepare import prepare_rgbd
from sft.rgbd.sensor import render_sensor_view

MPU = 0.1


@pytest.fixture(scope="module")
def template() -> sft.Template:
    return sft.Template.grid(4.0, 6.0, 11, 16)


def _camera(w2c=None):
    cam = Camera.look_at(eye=(0.8, -6.5, 8.0), target=(0.0, 0.3, 0.3), width=200, height=150, fov_deg=60.0)
    return cam if w2c is None else Camera(cam.intrinsics[0], torch.as_tensor(w2c).float(), width=200, height=150)


def _turned_view(template, verts, axis, degrees, seed=1):
    """(colour view, cleaned depth in metres seen by a camera turned by ``degrees`` about ``axis``, the
    shift (pixels) that moves that depth back onto the colour at the cloth's centre)."""
    cam = _camera()
    view = render_sensor_view(template, verts, cam, metres_per_unit=MPU, seed=seed)
    turn = cv2.Rodrigues(np.asarray(axis, float) / np.linalg.norm(axis) * math.radians(degrees))[0]
    w2c = cam.world_to_camera[0].double().numpy().copy()
    w2c[:3, :3], w2c[:3, 3] = turn @ w2c[:3, :3], turn @ w2c[:3, 3]
    other = render_sensor_view(template, verts, _camera(w2c), metres_per_unit=MPU, seed=seed)
    # Cleaned first, as prepare_rgbd does: flying pixels at the roll's edges would pull the shift.
    depth = clean_depth(other.depth.astype(np.float32) / other.depth_scale)
    k, centre = view.intrinsics, np.asarray(verts, float).mean(0) * MPU
    project = lambda w2c_m: (k @ (w2c_m[:3, :3] @ centre + w2c_m[:3, 3]))  # noqa: E731
    a, b = project(view.world_to_camera), project(other.world_to_camera)
    expected = (a[0] / a[2] - b[0] / b[2], a[1] / a[2] - b[1] / b[2])
    return view, depth, expected


def _colour_camera(view) -> Camera:
    h, w = view.depth.shape
    return Camera(torch.from_numpy(view.intrinsics).float(), None, width=w, height=h)


@pytest.fixture(scope="module")
def rolled(template):
    return rolled_towel(template)


def test_registered_depth_is_left_alone(template, rolled):
    view, depth, _ = _turned_view(template, rolled, (1.0, 0.0, 0.0), 0.0)
    out, info = align_depth_to_colour(view.rgb, depth, _colour_camera(view), template)
    assert not info["evidence"] and info["shift_px"] == [0.0, 0.0] and info["rotation_deg"] == 0.0
    assert out is depth


@pytest.mark.parametrize("shape", ["rolled", "flat, 3 mm thick"])
@pytest.mark.parametrize("axis", [(1.0, 0.0, 0.0), (0.6, -0.8, 0.0)])
def test_a_turned_depth_camera_is_found_and_undone(template, rolled, axis, shape):
    verts = rolled if shape == "rolled" else template.verts + torch.tensor([0.0, 0.0, 0.03])
    view, depth, expected = _turned_view(template, verts, axis, 1.5)
    cam = _colour_camera(view)
    info = estimate_depth_shift(view.rgb, depth, cam, template)
    assert info["evidence"] and info["score"] > info["score_at_zero"]
    # Within 2 pixels of the 4.5-pixel shift (the roll's heights lie inside its colours, so the peak
    # is broad: about 1.5 pixels of bias on this scene; within half a pixel on the benchmark's).
    miss = np.hypot(info["shift_px"][0] - expected[0], info["shift_px"][1] - expected[1])
    assert miss < 2.0 and miss < 0.4 * np.hypot(*expected), (info, expected)
    # The re-registered depth agrees with the colour camera's own depth where the misregistered did
    # not (on the roll, the estimate's bias leaves about half of its pixels within 5 mm, against 6-24%
    # misregistered); with the true turn undone, nearly all are.
    aligned, info = align_depth_to_colour(view.rgb, depth, cam, template)
    assert info["rotation_deg"] == pytest.approx(1.5, abs=0.6)
    truth = view.depth.astype(np.float32) / view.depth_scale
    both = lambda d: (d > 0) & (truth > 0) & view.cloth_mask  # noqa: E731
    close = lambda d: float((np.abs(d - truth) < 0.005)[both(d)].mean())  # noqa: E731
    assert close(aligned) > 0.45 and close(aligned) > 2 * close(depth) and close(aligned) > close(depth) + 0.2
    undone = rotate_depth(depth, cam, cv2.Rodrigues(np.asarray(axis, float) / np.linalg.norm(axis) * math.radians(-1.5))[0])
    assert close(undone) > 0.95


@pytest.mark.parametrize("seed", [1, 2, 3, 4])
def test_the_box_is_not_dragged_onto_the_cloth(template, seed):
    """A flat cloth 3 mm thick, registered, with the box beside it (raised, no cloth colours): no
    shift; and the same cloth lying exactly on the table (a synthetic mesh with no thickness) gives
    no evidence at all."""
    thick = template.verts + torch.tensor([0.0, 0.0, 0.03])
    view = render_sensor_view(template, thick, _camera(), metres_per_unit=MPU, seed=seed)
    depth = clean_depth(view.depth.astype(np.float32) / view.depth_scale)
    info = estimate_depth_shift(view.rgb, depth, _colour_camera(view), template)
    assert info["height_difference_m"] == pytest.approx(0.003, abs=0.001)
    assert np.hypot(*info["shift_px"]) < 0.75, info
    view = render_sensor_view(template, template.verts, _camera(), metres_per_unit=MPU, seed=seed)
    depth = clean_depth(view.depth.astype(np.float32) / view.depth_scale)
    info = estimate_depth_shift(view.rgb, depth, _colour_camera(view), template)
    assert not info["evidence"] and info["height_difference_m"] < 0.001


def test_shift_rotation_moves_the_pixel_by_the_shift():
    cam = _camera()
    k = cam.intrinsics[0].double().numpy()

    def moved(r, u, v):
        q = k @ r @ np.array([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], 1.0])
        return q[0] / q[2] - u, q[1] / q[2] - v

    for at in (None, (150.0, 30.0)):
        r = shift_rotation((7.0, -4.0), cam, at=at)
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
        u, v = (k[0, 2], k[1, 2]) if at is None else at
        np.testing.assert_allclose(moved(r, u, v), [7.0, -4.0], atol=1e-9)
        # A pixel 10 pixels away moves by nearly the same.
        np.testing.assert_allclose(moved(r, u - 8.0, v + 6.0), [7.0, -4.0], atol=0.3)
    np.testing.assert_array_equal(shift_rotation((0.0, 0.0), cam), np.eye(3))


def test_prepare_reports_and_can_skip_the_check(template, rolled):
    view, depth, _ = _turned_view(template, rolled, (1.0, 0.0, 0.0), 1.5)
    frame = RGBD(rgb=view.rgb, depth=depth, camera=_colour_camera(view))
    on = prepare_rgbd(frame, template, metres_per_unit=MPU)
    off = prepare_rgbd(frame, template, metres_per_unit=MPU, align=False)
    assert on.info["registration"]["evidence"] and off.info["registration"] is None


def test_bad_arrays_are_refused(template):
    cam = _camera()
    depth = np.ones((150, 200), np.float32)
    with pytest.raises(ValueError, match=r"rgb must be a uint8 array of shape \(150, 200, 3\)"):
        estimate_depth_shift(np.zeros((150, 100, 3), np.uint8), depth, cam, template)
    with pytest.raises(ValueError, match="depth must be an"):
        estimate_depth_shift(np.zeros((150, 200, 3), np.uint8), depth[None], cam, template)
    # No valid depth: no evidence (the scene analysis then says why the frame is unusable).
    assert not estimate_depth_shift(np.zeros((150, 200, 3), np.uint8), 0 * depth, cam, template)["evidence"]
