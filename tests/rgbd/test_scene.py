"""Scene analysis and preparation of raw RGB-D frames (sft.rgbd.scene, sft.rgbd.prepare), on frames
from the simulated sensor, whose truth (labels, pose, scale) is known."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import sft
from sft.camera import Camera
from sft.errors import InputError
from sft.examples._make import rolled_towel
from sft.rgbd.io import RGBD
from sft.rgbd.prepare import _crop_depth_and_mask, crop_square, prepare_rgbd
from sft.rgbd.scene import (
    _check_scale,
    _cloth_seeds,
    _clusters_above,
    _fill_depthless_holes,
    _grow_seeds,
    _surrounded_by,
    _hs_histogram,
    _one_cloth,
    _table_frame,
    analyse_scene,
    cloth_table_likelihood,
    fit_table_plane,
    visible_area,
)
from sft.rgbd.sensor import render_sensor_view

MPU = 0.1


@pytest.fixture(scope="module")
def template() -> sft.Template:
    return sft.Template.grid(4.0, 6.0, 11, 16)


def _camera(width=200, height=150, eye=(0.8, -6.5, 8.0), fov=60.0):
    return Camera.look_at(eye=eye, target=(0.0, 0.3, 0.3), width=width, height=height, fov_deg=fov)


def _frame(view) -> RGBD:
    h, w = view.depth.shape
    cam = Camera(torch.from_numpy(view.intrinsics).float(), None, width=w, height=h)
    return RGBD(rgb=view.rgb, depth=view.depth.astype(np.float32) / view.depth_scale, camera=cam)


def _iou(a, b) -> float:
    return float((a & b).sum() / (a | b).sum())


@pytest.fixture(scope="module")
def rolled(template):
    verts = rolled_towel(template)
    return verts, render_sensor_view(template, verts, _camera(), metres_per_unit=MPU, seed=1)


def test_scene_of_a_rolled_towel_beside_a_box(template, rolled):
    verts, view = rolled
    scene = analyse_scene(view.rgb, _frame(view).depth, _frame(view).camera, template, metres_per_unit=MPU)
    assert _iou(scene.mask, view.cloth_mask) > 0.95
    assert not (scene.mask & (view.labels == 3)).any()  # the box is not cloth
    # The table plane: its normal is the true world z axis seen from the camera, up to a degree.
    true_up = view.world_to_camera[:3, 2]
    assert math.degrees(math.acos(min(1.0, float(scene.plane[:3] @ true_up)))) < 1.0
    # Cloth points are on or above the table in the frame found.
    assert np.percentile(scene.heights[scene.mask & (view.depth > 0)], 5) > -0.01
    # The frame is rigid and its z axis is the plane normal.
    r = scene.world_to_camera[:3, :3]
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-9)
    np.testing.assert_allclose(r[:, 2], scene.plane[:3], atol=1e-9)


def test_flat_cloth_needs_colour_not_depth(template):
    """A cloth lying flat is level with the table: only its colours tell it apart (a brown patch of
    this texture next to the wooden table is where the two are confused)."""
    view = render_sensor_view(template, template.verts, _camera(), metres_per_unit=MPU, seed=2)
    frame = _frame(view)
    scene = analyse_scene(view.rgb, frame.depth, frame.camera, template, metres_per_unit=MPU)
    assert _iou(scene.mask, view.cloth_mask) > 0.9
    assert not (scene.mask & ~view.cloth_mask).any()
    # Flat and fully visible: the visible area is the template's, less what the mask missed.
    found = scene.mask.sum() / view.cloth_mask.sum()
    assert scene.visible_area == pytest.approx(24.0 * MPU**2 * found, rel=0.03)
    # The in-plane pose: world y lies along the cloth's longer side (template y), up to sign.
    true_y = view.world_to_camera[:3, 1]
    assert abs(float(scene.world_to_camera[:3, 1] @ true_y)) > math.cos(math.radians(3.0))


def test_prepare_fits_scale_and_crops(template):
    view = render_sensor_view(template, template.verts, _camera(), metres_per_unit=MPU, seed=3)
    prepared = prepare_rgbd(_frame(view), template, fit_scale=True, working_size=96)
    assert prepared.metres_per_unit == pytest.approx(MPU, rel=0.03)
    obs = prepared.observation
    assert (obs.width, obs.height) == (96, 96) and obs.mask.any()
    # The crop spans the training cameras' field of view: the same focal length in pixels as theirs.
    from sft.rgbd.prepare import training_fov_deg

    assert float(obs.camera.intrinsics[0, 0, 0]) == pytest.approx(48.0 / math.tan(math.radians(training_fov_deg() / 2)), rel=0.01)
    assert (obs.depth[~obs.mask] == 0).all() and (obs.rgb[:, ~obs.mask[0]] == 0).all()
    # Back-projected cloth pixels lie on the table plane z = 0 of the frame found, in template units.
    pts = obs.camera.depth_to_points(obs.depth[None])[0][obs.mask[0] & (obs.depth[0] > 0)]
    assert pts[:, 2].abs().quantile(0.9) < 0.05
    # And the cloth's extent is the template's (scale fitted): about 4 x 6 units.
    spread = pts[:, :2] - pts[:, :2].mean(0)
    evals = torch.linalg.eigvalsh(spread.T @ spread / len(spread))
    np.testing.assert_allclose(torch.sqrt(12 * evals).numpy(), [4.0, 6.0], rtol=0.06)


def test_wrong_scale_is_refused(template):
    view = render_sensor_view(template, template.verts, _camera(), metres_per_unit=MPU, seed=3)
    with pytest.raises(InputError, match="--fit-scale"):
        prepare_rgbd(_frame(view), template, metres_per_unit=1.0)


def test_several_cloths_are_refused(template):
    v = template.verts
    two = sft.Template(verts=torch.cat([v - torch.tensor([2.6, 0, 0]), v + torch.tensor([2.6, 0, 0])]),
                       faces=torch.cat([template.faces, template.faces + len(v)]),
                       uvs=torch.cat([template.uvs, template.uvs]), texture=template.texture)
    view = render_sensor_view(two, two.verts, _camera(eye=(0.0, -5.0, 10.0)), metres_per_unit=MPU, distractor=False, seed=4)
    with pytest.raises(InputError, match="several cloths"):
        analyse_scene(view.rgb, _frame(view).depth, _frame(view).camera, template)


def test_no_table_plane():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-1, 1, (2000, 3)) + np.array([0, 0, 3.0])  # a cloud with no plane in it
    with pytest.raises(InputError, match="no table plane"):
        fit_table_plane(pts, distance=0.005)


def test_cloth_filling_the_image_is_refused(template):
    # So close that the cloth covers every pixel: nothing to tell it from.
    view = render_sensor_view(template, template.verts, Camera.look_at(eye=(0, 0, 2.0), target=(0, 0, 0), up=(0, 1, 0),
                                                                    width=64, height=48, fov_deg=60.0),
                              metres_per_unit=MPU, distractor=False, seed=5)
    assert view.cloth_mask.all()
    with pytest.raises(InputError, match="whole image|no cloth"):
        analyse_scene(view.rgb, _frame(view).depth, _frame(view).camera, template)


def _plane_points(f, z0, slope, h=80, w=80):
    v, u = np.mgrid[0:h, 0:w]
    x, y = (u - 39.5) / f, (v - 39.5) / f
    z = z0 / (1.0 - slope * x)  # the plane Z = z0 + slope * X seen through the pixel rays
    return np.stack([x * z, y * z, z], -1)


def test_visible_area_analytic():
    mask = np.zeros((80, 80), bool)
    mask[20:60, 20:60] = True
    # Fronto-parallel at z = 2, f = 100: each pixel is 0.02 x 0.02, the 40 x 40 patch 0.64.
    flat = _plane_points(100.0, 2.0, 0.0)
    assert visible_area(flat, mask) == pytest.approx(0.64, rel=1e-6)
    assert visible_area(flat, mask, stride=3) == pytest.approx(0.64, rel=1e-6)
    # Tilted by 60 degrees and seen from far (nearly orthographic): the area doubles.
    tilted = _plane_points(5000.0, 100.0, math.tan(math.radians(60)))
    footprint = (40 * 100.0 / 5000.0) ** 2
    assert visible_area(tilted, mask, max_edge=1.0) == pytest.approx(2 * footprint, rel=0.03)
    # A depth edge splits the patch: the cells across it are skipped, not counted as a wall.
    step = flat.copy()
    step[:, 40:] *= 2.0
    assert visible_area(step, mask, max_edge=0.1) < 0.64 * 2.6


def test_crop_square_contains_the_mask():
    mask = np.zeros((50, 80), bool)
    mask[10:20, 30:70] = True
    x0, y0, side = crop_square(mask, margin=0.1)
    assert side == 48 and x0 <= 30 and x0 + side >= 70 and y0 <= 10 and y0 + side >= 20


# --------------------------------------------------------------------------- the steps of analyse_scene
def _square(shape, top, left, side):
    m = np.zeros(shape, bool)
    m[top : top + side, left : left + side] = True
    return m


def _solid(shape, colour):
    return np.broadcast_to(np.array(colour, np.uint8), shape + (3,)).copy()


def test_clusters_above():
    """A table at 1 m (1 cm pixels) with two boxes above it, a red and a blue one, and a speck."""
    shape = (60, 60)
    y, x = np.mgrid[0:60, 0:60] * 0.01
    pts = np.stack([x, y, np.ones(shape)], -1)
    red, blue, speck = _square(shape, 5, 5, 16), _square(shape, 35, 35, 21), _square(shape, 5, 50, 4)
    pts[red, 2], pts[blue, 2], pts[speck, 2] = 0.9, 0.8, 0.9
    heights = np.where(red | speck, 0.1, np.where(blue, 0.2, 0.0))
    rgb = _solid(shape, (120, 120, 110))
    rgb[red], rgb[blue], rgb[speck] = (200, 20, 20), (20, 20, 200), (200, 20, 20)
    above = red | blue | speck
    clusters = _clusters_above(rgb, pts, above, above, heights, _hs_histogram(_solid((8, 8), (200, 20, 20))), eps=0.02)
    clusters.sort(key=lambda c: c["pixels"])
    assert [c["pixels"] for c in clusters] == [256, 441]  # the speck (16 pixels) is below the 30-pixel minimum
    assert (clusters[0]["mask"] == red).all() and (clusters[1]["mask"] == blue).all()
    assert [c["max_height"] for c in clusters] == pytest.approx([0.1, 0.2])
    assert clusters[0]["texture_distance"] < 0.05 and clusters[1]["texture_distance"] > 0.95
    assert _clusters_above(rgb, pts, speck, speck & _square(shape, 5, 50, 3), heights, None, eps=0.02) == []  # 9 points


def test_cloth_seeds():
    shape = (4, 4)
    masks = [_square(shape, 0, 0, 1), _square(shape, 1, 1, 1), _square(shape, 2, 2, 1), _square(shape, 3, 3, 1)]
    clusters = [{"mask": m, "texture_distance": d} for m, d in zip(masks, (0.3, 0.2, 0.5, 0.95))]
    seeds = _cloth_seeds(clusters, 0.25, shape)
    # cloth up to min(0.9, max(0.25, 0.2 + 0.15)) = 0.35
    assert [c["cloth"] for c in clusters] == [True, True, False, False]
    np.testing.assert_array_equal(seeds, masks[0] | masks[1])
    assert not _cloth_seeds([], 0.6, shape).any()


def test_surrounded_by():
    shape = (20, 20)
    blob = _square(shape, 8, 8, 4)
    assert _surrounded_by(blob, np.ones(shape, bool)) == 1.0
    assert _surrounded_by(blob, np.zeros(shape, bool)) == 0.0
    left = np.zeros(shape, bool)
    left[:, :10] = True  # the left half of the ring (its columns 5-9 of 5-14)
    assert _surrounded_by(blob, left) == pytest.approx(0.5, abs=0.1)


def test_grow_seeds():
    """A red square on a grey table, flat (all near the table): GrabCut grows a seed to the square.
    A cluster that failed the texture test is kept out when the table surrounds it (a red box on
    the table) and left to the colours when the cloth does (a ridge of the square)."""
    shape = (60, 80)
    square = _square(shape, 15, 25, 30)
    box = _square(shape, 2, 2, 8)
    rng = np.random.default_rng(0)
    rgb = np.where((square | box)[..., None], _solid(shape, (190, 30, 30)), _solid(shape, (110, 105, 100)))
    rgb = np.clip(rgb + rng.normal(0, 4, rgb.shape), 0, 255).astype(np.uint8)
    valid, none = np.ones(shape, bool), np.zeros(shape, bool)
    ridge = _square(shape, 24, 34, 6)
    near = valid & ~ridge & ~box  # the ridge and the box stand above the table
    tex_hist = _hs_histogram(_solid((8, 8), (190, 30, 30)))
    grown = _grow_seeds(rgb, valid, valid & ~box, none, _square(shape, 28, 38, 4), [], tex_hist)
    assert _iou(grown & ~box, square) > 0.95  # (the red box, left to the colours, may join)
    clusters = [{"mask": ridge, "cloth": False}, {"mask": box, "cloth": False}]
    seeds = _square(shape, 18, 28, 24) & ~ridge  # the cloth standing above the table around the ridge
    mask = _grow_seeds(rgb, valid, near, none, seeds, clusters, tex_hist)
    assert [c["enclosed"] for c in clusters] == [True, False]
    assert _iou(mask, square) > 0.95 and mask[ridge].all() and not mask[box].any()
    grey = _hs_histogram(_solid((8, 8), (30, 200, 30)))  # colours found nowhere in the image
    with pytest.raises(InputError, match="no cloth found: nothing stands above the table"):
        _grow_seeds(rgb, valid, valid, none, none, [], grey)
    with pytest.raises(InputError, match="would cover the whole image"):
        _grow_seeds(rgb, valid, valid, none, ~_square(shape, 0, 0, 2), [], grey)


def test_cloth_table_likelihood_against_a_loop():
    """Each pixel's log ratio of the texture's histogram to the table's, counted by hand."""
    rng = np.random.default_rng(3)
    shape = (30, 40)
    rgb = rng.integers(0, 256, (*shape, 3), dtype=np.uint8)
    near = rng.random(shape) < 0.7
    seeds = _square(shape, 10, 10, 6)
    tex = _hs_histogram(rng.integers(0, 256, (16, 16, 3), dtype=np.uint8))
    got = cloth_table_likelihood(rgb, tex, near, seeds)
    import cv2

    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
    far = cv2.distanceTransform((~seeds).astype(np.uint8), cv2.DIST_L2, 3) > 0.05 * 40
    table = near & far
    counts = np.zeros((30, 32))
    for y, x in zip(*np.nonzero(table)):
        counts[int(hsv[y, x, 0]) * 30 // 180, int(hsv[y, x, 1]) * 32 // 256] += 1
    counts /= counts.sum()
    for y in range(0, 30, 7):
        for x in range(0, 40, 9):
            b = (int(hsv[y, x, 0]) * 30 // 180, int(hsv[y, x, 1]) * 32 // 256)
            want = np.clip(np.log(max(tex[b], 1e-9) / max(counts[b], 1e-9)), -3, 3)
            assert got[y, x] == pytest.approx(want, abs=1e-4)


@pytest.mark.parametrize("eye", [(0.8, -6.5, 8.0), (3.0, -5.0, 7.0)])
def test_mask_of_a_textured_cloth_lying_flat(eye):
    """The procedural texture lying flat on the table but for a bump at its centre (the only
    depth seed): the mask keeps the corners and edges on the table, IoU with the truth >= 0.99
    (GrabCut's cut alone cut corners off, IoU about 0.98)."""
    t = sft.Template.grid(4.0, 6.0, 21, 31)
    v = t.verts.clone()
    r2 = ((v[:, :2] - v[:, :2].mean(0)) ** 2).sum(-1)
    v[:, 2] = 0.02 + 0.6 * torch.exp(-r2 / 0.8)
    cam = Camera.look_at(eye=eye, target=(0.0, 0.3, 0.0), width=256, height=192, fov_deg=50.0)
    view = render_sensor_view(t, v, cam, metres_per_unit=MPU, seed=2)
    frame = _frame(view)
    scene = analyse_scene(frame.rgb, frame.depth, frame.camera, t, metres_per_unit=MPU)
    valid = frame.depth > 0
    assert _iou(scene.mask & valid, view.cloth_mask & valid) >= 0.99


def test_one_cloth():
    shape = (40, 40)
    big, speck = _square(shape, 5, 5, 20), _square(shape, 30, 30, 3)
    valid = np.ones(shape, bool)
    mask, pieces = _one_cloth(big | speck, valid)
    np.testing.assert_array_equal(mask, big)
    assert pieces == [400, 9]
    with pytest.raises(InputError, match="several cloths in view: 2 separate pieces of 400, 144 pixels"):
        _one_cloth(big | _square(shape, 27, 27, 12), valid)
    with pytest.raises(InputError, match="segmentation came out empty"):
        _one_cloth(np.zeros(shape, bool), valid)
    with pytest.raises(InputError, match="covers the whole image"):
        _one_cloth(valid, valid)
    with pytest.raises(InputError, match="fewer than 50 pixels with depth"):
        _one_cloth(big, ~big)


def test_table_frame():
    """A 0.2 x 0.6 m footprint (long along the camera's y) on a table 2 m in front of the camera."""
    plane = np.array([0.0, 0.0, -1.0, 2.0])  # z = 2, the normal towards the camera at the origin
    x, y = np.meshgrid(np.linspace(-0.1, 0.1, 41), np.linspace(-0.3, 0.3, 121))
    pts = np.stack([x.ravel() + 0.05, y.ravel() + 0.1, np.full(x.size, 2.0)], 1)
    pts[::7, 2] -= 0.05  # points above the table do not move the frame: they are dropped onto it
    frame, evals = _table_frame(pts, plane)
    np.testing.assert_allclose(frame[:3, 3], [0.05, 0.1, 2.0], atol=1e-9)
    np.testing.assert_allclose(frame[:3, :3], [[1, 0, 0], [0, -1, 0], [0, 0, -1]], atol=1e-9)  # y along the long side
    np.testing.assert_allclose(frame[3], [0, 0, 0, 1])
    np.testing.assert_allclose(2 * np.sqrt(3 * evals), [0.2, 0.6], rtol=0.03)  # a uniform side: var = side^2 / 12


def test_check_scale(template):
    assert _check_scale(0.2, template, MPU) == pytest.approx(24.0 * MPU**2)  # 4 x 6 units at 0.1 m
    for area in (0.01, 0.5):
        with pytest.raises(InputError, match=f"{area:.4g} m\\^2 of visible surface but the template covers 0.24 m\\^2"):
            _check_scale(area, template, MPU)


def test_crop_depth_and_mask_against_blocks():
    """A 2:1 reduction: each working pixel is its 2 x 2 block (cloth when half of it is; the mean
    of its valid depths when half of it has one), as a loop over the blocks says."""
    rng = np.random.default_rng(0)
    mask = np.zeros((64, 64), bool)
    mask[10:50, 13:47] = True
    mask[30:36, 5:13] = True
    yy, xx = np.mgrid[0:64, 0:64]
    depth = np.where(mask & (rng.random((64, 64)) > 0.2), 1.0 + 0.01 * xx + 0.02 * yy, 0.0).astype(np.float32)
    d, m = _crop_depth_and_mask(depth, mask, 0, 0, 64, 32)
    for y in range(32):
        for x in range(32):
            bm, bd = mask[2 * y:2 * y + 2, 2 * x:2 * x + 2], depth[2 * y:2 * y + 2, 2 * x:2 * x + 2]
            assert m[y, x] == (bm.mean() >= 0.5)
            ok = m[y, x] and (bd > 0).mean() >= 0.5
            assert d[y, x] == pytest.approx(bd[bd > 0].mean() if ok else 0.0, abs=1e-5)


def test_fill_depthless_holes():
    """Enclosed holes of the mask without depth become cloth; one through which the table's depth
    is seen stays, and so does everything open to the image's border."""
    shape = (40, 40)
    mask = _square(shape, 5, 5, 30)
    dropped, window = _square(shape, 10, 10, 5), _square(shape, 20, 20, 6)
    mask &= ~(dropped | window)
    valid = ~dropped
    valid[0, :] = False  # the border region's validity does not matter
    out, added = _fill_depthless_holes(mask, valid)
    np.testing.assert_array_equal(out, mask | dropped)
    assert added == 25
    out, added = _fill_depthless_holes(mask, np.ones(shape, bool))
    np.testing.assert_array_equal(out, mask)
    assert added == 0
