"""Reading camera files (sft.rgbd.io) and depth cleaning (sft.rgbd.clean)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch

from sft.camera import Camera
from sft.errors import InputError
from sft.rgbd.clean import clean_depth, fill_small_holes, remove_flying_pixels, smooth_depth
from sft.rgbd.io import read_extrinsics, read_rgbd, register_depth, rotate_depth


def _write_frame(folder, depth_m, *, scale=1000.0, fx=100.0, cx=None, cy=None, rgb_size=None):
    h, w = depth_m.shape
    rh, rw = rgb_size or (h, w)
    rgb = np.full((rh, rw, 3), 120, np.uint8)
    cv2.imwrite(str(folder / "rgb.png"), rgb)
    cv2.imwrite(str(folder / "depth.png"), np.round(depth_m * scale).astype(np.uint16))
    k = [fx, 0, 0, 0, fx, 0, (rw - 1) / 2 if cx is None else cx, (rh - 1) / 2 if cy is None else cy, 1]
    (folder / "intrinsics.json").write_text(json.dumps({"width": rw, "height": rh, "intrinsic_matrix": k}))
    return folder / "rgb.png", folder / "depth.png", folder / "intrinsics.json"


def test_read_rgbd_millimetres(tmp_path):
    depth = np.full((40, 50), 0.8, np.float32)
    depth[:5] = 0.0
    frame = read_rgbd(*_write_frame(tmp_path, depth))
    assert frame.rgb.shape == (40, 50, 3) and frame.depth.shape == (40, 50)
    np.testing.assert_allclose(frame.depth, depth, atol=1e-6)
    # The pose relative to the table is unknown: no extrinsics are kept.
    assert torch.equal(frame.camera.world_to_camera[0], torch.eye(4))


def test_depth_in_metres_declared_as_millimetres(tmp_path):
    files = _write_frame(tmp_path, np.full((20, 20), 0.9, np.float32), scale=1.0)  # 16-bit values of ~1
    with pytest.raises(InputError, match="--depth-scale 1"):
        read_rgbd(*files)
    files = _write_frame(tmp_path, np.full((20, 20), 0.9, np.float32), scale=1000.0)
    with pytest.raises(InputError, match="farther than"):
        read_rgbd(*files, depth_scale=1.0)


def test_empty_depth_and_bad_files(tmp_path):
    files = _write_frame(tmp_path, np.zeros((20, 20), np.float32))
    with pytest.raises(InputError, match="no valid depth"):
        read_rgbd(*files)
    files = _write_frame(tmp_path, np.full((20, 20), 1.0, np.float32))
    data = files[1].read_bytes()
    files[1].write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="cannot decode"):
        read_rgbd(*files)
    cv2.imwrite(str(files[1]), np.full((20, 20), 100, np.uint8))
    with pytest.raises(InputError, match="16-bit"):
        read_rgbd(*files)


def test_principal_point_outside_the_image(tmp_path):
    files = _write_frame(tmp_path, np.full((20, 30), 1.0, np.float32), cx=45.0)
    with pytest.raises(InputError, match="principal point"):
        read_rgbd(*files)


def test_size_mismatch_needs_registration(tmp_path):
    files = _write_frame(tmp_path, np.full((20, 30), 1.0, np.float32), rgb_size=(40, 60))
    with pytest.raises(InputError, match="register"):
        read_rgbd(*files)


def test_register_depth_against_reprojection():
    # A fronto-parallel wall at 1 m seen by a depth camera 5 cm to the colour camera's left: in the
    # colour image it is still at z = 1 m, and a point at pixel u in depth lands at u + fx * tx / z.
    kd = torch.tensor([[50.0, 0, 19.5], [0, 50.0, 14.5], [0, 0, 1]])
    kc = torch.tensor([[100.0, 0, 39.5], [0, 100.0, 29.5], [0, 0, 1]])
    dcam, ccam = Camera(kd, width=40, height=30), Camera(kc, width=80, height=60)
    depth = np.zeros((30, 40), np.float32)
    depth[10, 20] = 1.0
    t = np.eye(4)
    t[0, 3] = 0.05
    out = register_depth(depth, dcam, ccam, t)
    u = 100.0 * ((20 - 19.5) / 50.0 + 0.05) + 39.5
    v = 100.0 * ((10 - 14.5) / 50.0) + 29.5
    assert out[int(round(v)), int(round(u))] == pytest.approx(1.0)
    assert (out > 0).sum() == 1
    # Two depth pixels on one colour pixel: the nearer wins.
    depth2 = np.zeros((30, 40), np.float32)
    depth2[10, 20], depth2[10, 21] = 2.0, 1.0
    squeeze = Camera(torch.tensor([[1.0, 0, 39.5], [0, 1.0, 29.5], [0, 0, 1]]), width=80, height=60)
    assert register_depth(depth2, dcam, squeeze, np.eye(4)).max() == pytest.approx(1.0)


def _plane_depth(k: np.ndarray, normal: np.ndarray, offset: float, h: int, w: int) -> np.ndarray:
    """Exact z-depth of the plane n . X = offset (camera frame) at every pixel centre."""
    us, vs = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([(us - k[0, 2]) / k[0, 0], (vs - k[1, 2]) / k[1, 1], np.ones_like(us)], -1)
    return offset / (rays @ normal)


def test_rotate_depth_against_a_tilted_plane():
    # A table 1 m away tilted 30 degrees, seen by a camera then turned 2 degrees about its centre:
    # the plane's depth in the turned camera is known exactly (the plane n . X = d becomes
    # (R n) . X = d). Resampling by the homography is exact up to the bilinear interpolation of a
    # smooth depth; rounding each point to its nearest pixel (register_depth) is not.
    k = np.array([[120.0, 0, 39.5], [0, 120.0, 29.5], [0, 0, 1]])
    camera = Camera(torch.tensor(k, dtype=torch.float32), width=80, height=60)
    normal = np.array([0.0, -np.sin(np.radians(30)), np.cos(np.radians(30))])
    depth = _plane_depth(k, normal, 1.0, 60, 80).astype(np.float32)
    rot = cv2.Rodrigues(np.array([0.02, -0.025, 0.0]) / np.linalg.norm([0.02, -0.025]) * np.radians(2.0))[0]
    truth = _plane_depth(k, rot @ normal, 1.0, 60, 80)
    out = rotate_depth(depth, camera, rot)
    inner = out > 0
    assert inner.mean() > 0.8  # only a border the turn brings in from outside the image is empty
    assert np.abs(out - truth)[inner].max() < 2e-4  # metres, at 1 m
    t = np.eye(4)
    t[:3, :3] = rot
    rounded = register_depth(depth, camera, camera, t)
    both = inner & (rounded > 0)
    assert np.abs(rounded - truth)[both].mean() > 10 * np.abs(out - truth)[both].mean()
    # No turn: the same depth; invalid pixels stay invalid and do not bleed into their neighbours.
    holed = depth.copy()
    holed[20:25, 30:40] = 0.0
    same = rotate_depth(holed, camera, np.eye(3))
    np.testing.assert_allclose(same[same > 0], holed[same > 0], rtol=1e-6)
    assert (same[20:25, 30:40] == 0).all() and (same > 0).sum() == (holed > 0).sum()


def test_read_extrinsics_forms(tmp_path):
    m = np.eye(4)
    m[:3, 3] = [0.015, 0, 0]
    (tmp_path / "a.json").write_text(json.dumps({"depth_to_color": m.tolist()}))
    (tmp_path / "b.json").write_text(json.dumps({"rotation": np.eye(3).ravel().tolist(), "translation": [0.015, 0, 0]}))
    np.testing.assert_allclose(read_extrinsics(tmp_path / "a.json"), m)
    np.testing.assert_allclose(read_extrinsics(tmp_path / "b.json"), m)
    (tmp_path / "c.json").write_text(json.dumps((2 * np.eye(4)).tolist()))
    with pytest.raises(InputError, match="rotation"):
        read_extrinsics(tmp_path / "c.json")


def test_flying_pixels_removed_and_edges_kept():
    depth = np.full((20, 20), 2.0, np.float32)
    depth[:, :10] = 1.0  # a step edge: both sides are real surfaces
    depth[5, 10] = 1.5  # a point hanging between them
    out = remove_flying_pixels(depth)
    assert out[5, 10] == 0.0
    assert (out[:, 9] == 1.0).all() and (np.delete(out[:, 10], 5) == 2.0).all()
    assert (out > 0).sum() == 399


def test_fill_small_holes_only():
    depth = np.full((40, 40), 1.0, np.float32)
    depth[10:12, 10:12] = 0.0  # small, enclosed: filled
    depth[20:35, 20:35] = 0.0  # large: stays a hole
    depth[0:3, 0:3] = 0.0  # open to the border: stays
    out = fill_small_holes(depth, max_area=16)
    np.testing.assert_allclose(out[10:12, 10:12], 1.0, atol=1e-4)
    assert (out[20:35, 20:35] == 0).all() and (out[0:3, 0:3] == 0).all()


def test_smoothing_reduces_noise_without_crossing_edges():
    rng = np.random.default_rng(0)
    depth = np.full((60, 60), 1.0, np.float32)
    depth[:, 30:] = 1.5
    noisy = depth + rng.normal(0, 0.002, depth.shape).astype(np.float32)
    out = smooth_depth(noisy)
    assert np.std(out[5:55, 5:25] - 1.0) < 0.6 * np.std(noisy[5:55, 5:25] - 1.0)
    assert np.abs(out[:, 28] - 1.0).max() < 0.01 and np.abs(out[:, 31] - 1.5).max() < 0.01
    assert clean_depth(np.zeros((8, 8), np.float32)).max() == 0.0
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        clean_depth(np.zeros((2, 8, 8), np.float32))
