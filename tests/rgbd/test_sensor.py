"""The simulated RGB-D sensor: exact when its effects are off, each effect as specified when on."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch

import sft
from sft.render.cameras import sample_camera
from sft.errors import InputError
from sft.render import render_template
from sft.render.shading import DEFAULT_AMBIENT, DEFAULT_LIGHT, lambert
from sft.rgbd.sensor import (
    _BACKGROUND_RGB,
    LABELS,
    SensorModel,
    SensorView,
    _cast,
    _check_inputs,
    _colour,
    render_sensor_view,
    save_sensor_view,
)
from sft.rgbd.sensor_noise import degrade_depth, drop_blobs, flying_pixels
from sft.rgbd.sensor_scene import (
    DISTRACTOR_RGB,
    TABLE_DEPTH,
    box_bounds,
    box_mesh,
    place_distractor,
    project,
    raycasting_scene,
    rectangle,
    wood,
)

MPU = 0.1
OFF = SensorModel(noise_at_1m=0.0, grazing_cos=0.0, flying_pixels=0.0, missing=0.0, rgb_noise=0.0)


@pytest.fixture(scope="module")
def template() -> sft.Template:
    return sft.Template.grid(4.0, 6.0, 9, 13, texture_px_per_unit=16)


@pytest.fixture(scope="module")
def verts(template) -> torch.Tensor:
    """A smooth bump in the middle of the towel; its border lies on the table."""
    v = template.verts.clone()
    v[:, 2] = 0.8 * torch.exp(-(v[:, 0] ** 2 + v[:, 1] ** 2) / 2.0)
    return v


@pytest.fixture(scope="module")
def camera(verts) -> sft.Camera:
    """A camera drawn as for data generation: obliquely down at the cloth from about 1 m."""
    return sample_camera(np.random.default_rng(0), verts.numpy(), shorter_side=4.0, width=160, height=120)


def _top_camera(height: float) -> sft.Camera:
    return sft.Camera.look_at(eye=(0.0, 0.0, height), target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), width=160, height=120, fov_deg=50.0)


def _heights(view: SensorView) -> np.ndarray:
    """World z (metres) of every pixel's back-projected depth."""
    depth = torch.from_numpy(view.depth_m)[None, None]
    return view.camera().to(dtype=torch.float64).depth_to_points(depth)[0, ..., 2].numpy()


class TestSensorView:
    def test_exact_when_effects_off(self, template, verts, camera):
        view = render_sensor_view(template, verts, camera, sensor=OFF)
        ref = render_template(template, camera, verts)
        mask = ref.mask[0, 0].numpy()
        np.testing.assert_array_equal(view.cloth_mask, mask)
        assert mask.sum() > 2000
        exact = ref.depth[0, 0].double().numpy() * MPU
        assert (view.depth[mask] > 0).all()
        assert np.abs(view.depth_m[mask] - exact[mask]).max() <= 1.0 / view.depth_scale
        # Same texture lookup and shading as the exact renderer.
        ref_rgb = np.round(ref.rgb[0].permute(1, 2, 0).numpy() * 255.0)
        assert np.abs(view.rgb[mask].astype(float) - ref_rgb[mask]).max() <= 1.0
        np.testing.assert_allclose(view.world_to_camera[:3, 3], camera.world_to_camera[0, :3, 3].double().numpy() * MPU, atol=1e-6)
        np.testing.assert_allclose(view.intrinsics, camera.intrinsics[0].double().numpy())
        assert view.rgb.dtype == np.uint8 and view.depth.dtype == np.uint16 and view.rgb.shape == (120, 160, 3)

    def test_table_fills_around_cloth(self, template):
        """The towel lying flat on z = 0 is in front of the table, which fills the rest of the view."""
        cam = _top_camera(10.0)
        view = render_sensor_view(template, template.verts, cam, distractor=False, sensor=SensorModel(), seed=1)
        np.testing.assert_array_equal(view.cloth_mask, render_template(template, cam).mask[0, 0].numpy())
        table = ~view.cloth_mask
        assert table.sum() > 5000
        assert (view.labels[table] == LABELS["table"]).all()
        assert (view.depth[table] > 0).all()
        # The table is a plane 1 m (plus 1e-3 units) below the camera, in mm with 2 mm noise.
        assert abs(view.depth_m[table].mean() - 1.0001) < 5e-4
        r, g, b = view.rgb[table].astype(float).mean(0)
        assert r > g > b  # wood, not grey

    def test_distractor_visible_above_table(self, template, verts, camera):
        view = render_sensor_view(template, verts, camera, sensor=OFF, seed=2)
        box = view.labels == LABELS["distractor"]
        assert box.sum() > 30
        z = _heights(view)
        assert np.median(z[box]) > 0.02
        assert z[box].min() > -2e-3 and z[box].max() < 0.1 + 2e-3
        table = view.labels == LABELS["table"]
        assert np.abs(z[table]).max() < 2e-3
        # Beside the cloth: footprints apart.
        lo, hi = view.cloth_verts.min(0), view.cloth_verts.max(0)
        blo, bhi = view.distractor_box
        assert ((bhi[:2] < lo[:2]) | (blo[:2] > hi[:2])).any()
        # Its whole footprint projects into the image.
        assert not box[0].any() and not box[-1].any() and not box[:, 0].any() and not box[:, -1].any()

    def test_noise_grows_as_z_squared(self, template, verts):
        noisy = SensorModel(noise_at_1m=0.004, grazing_cos=0.0, flying_pixels=0.0, rgb_noise=0.0)
        stds = []
        for height in (10.0, 20.0):  # 1 m and 2 m
            cam = _top_camera(height)
            a = render_sensor_view(template, verts, cam, distractor=False, sensor=noisy, seed=5)
            b = render_sensor_view(template, verts, cam, distractor=False, sensor=OFF, seed=5)
            flat = (a.labels == LABELS["table"]) & (a.depth > 0)
            diff = a.depth_m[flat] - b.depth_m[flat]
            stds.append(diff.std())
            expected = 0.004 * (height * MPU) ** 2
            assert abs(diff.std() / expected - 1.0) < 0.1, (height, diff.std(), expected)
        assert 3.4 < stds[1] / stds[0] < 4.6

    def test_missing_blobs(self, template, verts, camera):
        base = render_sensor_view(template, verts, camera, seed=3)
        holed = render_sensor_view(template, verts, camera, sensor=SensorModel(missing=0.1), seed=3)
        v0, v1 = base.depth > 0, holed.depth > 0
        assert not (v1 & ~v0).any()
        np.testing.assert_array_equal(holed.depth[v1], base.depth[v1])  # the other effects are unchanged
        dropped = v0 & ~v1
        assert 0.07 <= dropped.sum() / v0.sum() <= 0.13
        # Blobs, not salt: most dropped pixels have all 4 neighbours dropped or invalid too.
        gone = np.pad(~v1, 1, constant_values=True)
        inner = gone[:-2, 1:-1] & gone[2:, 1:-1] & gone[1:-1, :-2] & gone[1:-1, 2:]
        assert inner[dropped].mean() > 0.5

    def test_flying_pixels_between_sides(self, template, verts, camera):
        still = SensorModel(noise_at_1m=0.0, grazing_cos=0.0, flying_pixels=0.0, rgb_noise=0.0)
        flying = SensorModel(noise_at_1m=0.0, grazing_cos=0.0, flying_pixels=1.0, rgb_noise=0.0)
        a = render_sensor_view(template, verts, camera, sensor=still, seed=4).depth.astype(np.int64)
        b = render_sensor_view(template, verts, camera, sensor=flying, seed=4).depth.astype(np.int64)
        changed = a != b
        assert changed.sum() > 10
        pad = np.pad(a, 1, mode="edge")
        stack = np.stack([pad[1 + dy : 1 + dy + a.shape[0], 1 + dx : 1 + dx + a.shape[1]] for dy, dx in ((0, 0), (-1, 0), (1, 0), (0, -1), (0, 1))])
        stack = np.where(stack > 0, stack, a[None])  # only valid neighbours
        assert (b[changed] >= stack.min(0)[changed] - 1).all() and (b[changed] <= stack.max(0)[changed] + 1).all()
        # Mixed, not copied: many land strictly between the two sides.
        assert ((b > stack.min(0) + 5) & (b < stack.max(0) - 5))[changed].mean() > 0.5

    def test_holes_at_grazing_angles_and_range(self, template, verts, camera):
        sensor = SensorModel(noise_at_1m=0.0, grazing_cos=0.85, flying_pixels=0.0, rgb_noise=0.0, max_range=1.05)
        view = render_sensor_view(template, verts, camera, distractor=False, sensor=sensor)
        exact = render_sensor_view(template, verts, camera, distractor=False, sensor=OFF)
        table = exact.labels == LABELS["table"]
        # For the table, |cos| is the vertical component of the unit viewing ray.
        k_inv = np.linalg.inv(view.intrinsics)
        ys, xs = np.mgrid[0:120, 0:160]
        d = np.stack([xs, ys, np.ones_like(xs)], -1).astype(float) @ k_inv.T @ view.world_to_camera[:3, :3]
        cos = np.abs(d[..., 2]) / np.linalg.norm(d, axis=-1)
        near = exact.depth_m <= 1.05 - 1e-3
        keep = table & near & (cos > 0.85 + 1e-3)
        hole = table & ((cos < 0.85 - 1e-3) | (exact.depth_m > 1.05 + 1e-3))
        assert keep.sum() > 100 and hole.sum() > 100
        assert (view.depth[keep] > 0).all() and (view.depth[hole] == 0).all()
        assert view.depth_m.max() <= 1.05

    def test_same_seed_same_bytes(self, template, verts, camera):
        a = render_sensor_view(template, verts, camera, seed=7)
        b = render_sensor_view(template, verts, camera, seed=7)
        c = render_sensor_view(template, verts, camera, seed=8)
        np.testing.assert_array_equal(a.depth, b.depth)
        np.testing.assert_array_equal(a.rgb, b.rgb)
        assert (a.depth != c.depth).any() and (a.rgb != c.rgb).any()

    def test_save_load_round_trip(self, template, verts, camera, tmp_path):
        view = render_sensor_view(template, verts, camera, seed=9)
        save_sensor_view(view, tmp_path / "frame")
        cam = sft.Camera.load(tmp_path / "frame" / "intrinsics.json")
        assert (cam.width, cam.height) == (160, 120)
        np.testing.assert_allclose(cam.intrinsics[0].double().numpy(), view.intrinsics, rtol=1e-6)
        depth = cv2.imread(str(tmp_path / "frame" / "depth.png"), cv2.IMREAD_UNCHANGED)
        assert depth.dtype == np.uint16
        np.testing.assert_array_equal(depth, view.depth)
        rgb = cv2.cvtColor(cv2.imread(str(tmp_path / "frame" / "rgb.png"), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        np.testing.assert_array_equal(rgb, view.rgb)
        truth = json.loads((tmp_path / "frame" / "truth.json").read_text())
        assert truth["metres_per_unit"] == MPU
        np.testing.assert_allclose(truth["world_to_camera"], view.world_to_camera)
        np.testing.assert_allclose(truth["cloth_verts"], verts.double().numpy() * MPU, atol=1e-7)
        labels = cv2.imread(str(tmp_path / "frame" / "labels.png"), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(labels == LABELS["cloth"], view.cloth_mask)

    def test_overwrite_refused(self, template, verts, camera, tmp_path):
        view = render_sensor_view(template, verts, camera)
        save_sensor_view(view, tmp_path)
        before = (tmp_path / "depth.png").read_bytes()
        with pytest.raises(InputError, match=r"rgb\.png: already exists"):
            save_sensor_view(render_sensor_view(template, verts, camera, seed=1), tmp_path)
        assert (tmp_path / "depth.png").read_bytes() == before
        save_sensor_view(view, tmp_path, overwrite=True)

    def test_exception(self, template, verts, camera):
        with pytest.raises(ValueError, match=r"verts must have shape \(117, 3\) like the template, got \(116, 3\)"):
            render_sensor_view(template, verts[:-1], camera)
        with pytest.raises(TypeError, match="verts must be a torch.Tensor or numpy array, got list"):
            render_sensor_view(template, verts.tolist(), camera)
        with pytest.raises(ValueError, match="metres_per_unit must be a finite number > 0, got 0"):
            render_sensor_view(template, verts, camera, metres_per_unit=0.0)
        with pytest.raises(ValueError, match="camera must hold one camera, got a batch of 2"):
            render_sensor_view(template, verts, sft.Camera.stack([camera, camera]))
        with pytest.raises(ValueError, match="table_size must be 2 positive numbers"):
            render_sensor_view(template, verts, camera, table_size=(-1.0, 2.0))
        with pytest.raises(ValueError, match=r"SensorModel.missing must be in \[0, 1\), got 1.5"):
            SensorModel(missing=1.5)
        with pytest.raises(ValueError, match="SensorModel.depth_scale must be > 0"):
            SensorModel(depth_scale=0.0)
        with pytest.raises(ValueError, match="must fit a 16-bit PNG"):
            SensorModel(depth_scale=10000.0, max_range=10.0)
        with pytest.raises(TypeError, match="SensorModel.grazing_cos must be a real number, got str"):
            SensorModel(grazing_cos="0.1")


# --------------------------------------------------------------------------- the steps of render_sensor_view
def test_check_inputs(template, verts, camera):
    out = _check_inputs(template, verts, camera, OFF, 0)
    assert out.dtype == np.float64 and out.shape == (117, 3)
    np.testing.assert_array_equal(out, verts.double().numpy())
    np.testing.assert_array_equal(_check_inputs(template, verts.numpy(), camera, OFF, 3), out)
    with pytest.raises(ValueError, match="seed must be a non-negative integer, got -1"):
        _check_inputs(template, verts, camera, OFF, -1)
    with pytest.raises(TypeError, match="sensor must be a SensorModel, got dict"):
        _check_inputs(template, verts, camera, {}, 0)
    with pytest.raises(ValueError, match="verts must be finite"):
        _check_inputs(template, verts * float("nan"), camera, OFF, 0)


def _box_scene(template, table=True):
    """The flat towel, a 40 x 40 table and a unit box at x = 3 (clear of the towel), seen from 10 units up."""
    box = box_bounds(np.array([3.0, 0.0]), np.array([1.0, 1.0, 1.0]), -TABLE_DEPTH)
    scene, ids = raycasting_scene(template.verts.double().numpy(), template.faces.numpy(),
                                  table=(np.zeros(2), np.array([40.0, 40.0])) if table else None, box=box)
    cam = _top_camera(10.0)
    return _cast(scene, ids, cam, cam.world_to_camera[0].double().numpy()), box


def test_raycasting_scene_and_cast(template):
    hits, box = _box_scene(template)
    assert hits.hit.all() and hits.t.shape == (120 * 160,) and hits.points.shape == (120 * 160, 3)
    cloth, table, distractor = (hits.labels == LABELS[k] for k in ("cloth", "table", "distractor"))
    assert cloth.sum() > 1000 and table.sum() > 1000 and distractor.sum() > 50
    # The hit distance is the z-depth: 10 units down to the towel, 1e-3 more to the table.
    np.testing.assert_allclose(hits.t[cloth], 10.0, rtol=1e-5)
    np.testing.assert_allclose(hits.t[table], 10.0 + TABLE_DEPTH, rtol=1e-5)
    np.testing.assert_allclose(hits.points[cloth | table, 2], np.where(cloth, 0.0, -TABLE_DEPTH)[cloth | table], atol=1e-4)
    inside = (hits.points[distractor] >= box[0] - 1e-4) & (hits.points[distractor] <= box[1] + 1e-4)
    assert inside.all() and np.isclose(hits.points[distractor, 2], box[1, 2], atol=1e-4).sum() > 50  # its top
    # Normals turned towards the camera, which looks down its +z: straight up is -z in its frame.
    np.testing.assert_allclose(hits.normals[cloth], np.tile([0.0, 0.0, -1.0], (int(cloth.sum()), 1)), atol=1e-6)
    assert (hits.cos[cloth] > 0.9).all() and (hits.cos[cloth] <= 1.0 + 1e-12).all()


def test_colour(template):
    hits, _ = _box_scene(template, table=False)
    rgb = _colour(template, hits, (120, 160), rgb_noise=0.0, rng=np.random.default_rng(0))
    assert rgb.dtype == np.uint8 and rgb.shape == (120, 160, 3)
    miss = ~hits.hit.reshape(120, 160)
    assert miss.sum() > 1000
    assert (rgb[miss] == np.round(np.array(_BACKGROUND_RGB) * 255)).all()  # not shaded
    box = (hits.labels == LABELS["distractor"])
    shaded = lambert(torch.tensor(DISTRACTOR_RGB, dtype=torch.float64).expand(int(box.sum()), 3),
                     torch.from_numpy(hits.normals[box]), light=DEFAULT_LIGHT, ambient=DEFAULT_AMBIENT).numpy()
    np.testing.assert_array_equal(rgb.reshape(-1, 3)[box], np.round(shaded * 255))
    noisy = _colour(template, hits, (120, 160), rgb_noise=3.0, rng=np.random.default_rng(0))
    assert abs((noisy.astype(float) - rgb)[miss].std() - 3.0) < 0.3
    np.testing.assert_array_equal(noisy, _colour(template, hits, (120, 160), rgb_noise=3.0, rng=np.random.default_rng(0)))


def _streams():
    return {"rng_flying": np.random.default_rng(0), "rng_noise": np.random.default_rng(1), "rng_missing": np.random.default_rng(2)}


def test_degrade_depth():
    """A plane at 1 m beside one at 2 m (left and right halves)."""
    z = np.where(np.arange(50) < 25, 1.0, 2.0)[None].repeat(40, 0)
    valid, cos = np.ones(z.shape, bool), np.ones(z.shape)
    exact = degrade_depth(z, valid, cos, focal=100.0, sensor=OFF, **_streams())
    assert exact.dtype == np.uint16
    np.testing.assert_array_equal(exact, np.round(z * 1000))
    np.testing.assert_array_equal(degrade_depth(z + 4e-4, valid, cos, focal=100.0, sensor=OFF, **_streams()), exact)
    # holes: grazing rays, beyond the range, no hit
    cos[:10] = 0.1
    valid[:, 0] = False
    holed = degrade_depth(z, valid, cos, focal=100.0, sensor=SensorModel(noise_at_1m=0.0, grazing_cos=0.15, flying_pixels=0.0,
                                                                          max_range=1.5), **_streams())
    expected = exact.copy()
    expected[:10], expected[:, 0], expected[:, 25:] = 0, 0, 0
    np.testing.assert_array_equal(holed, expected)
    # noise: a std of noise_at_1m z^2, 4 mm at 1 m and 16 mm at 2 m
    noisy = degrade_depth(z, np.ones(z.shape, bool), np.ones(z.shape), focal=1e6,
                          sensor=SensorModel(noise_at_1m=0.004, flying_pixels=0.0, rgb_noise=0.0), **_streams())
    diff = noisy.astype(float) - exact
    assert diff[:, :25].std() == pytest.approx(4.0, rel=0.1) and diff[:, 25:].std() == pytest.approx(16.0, rel=0.1)


def test_flying_pixels():
    z = np.where(np.arange(20) < 10, 1.0, 2.0)[None].repeat(20, 0)
    valid = np.ones(z.shape, bool)
    out = flying_pixels(z, valid, 100.0, 1.0, np.random.default_rng(0))
    changed = out != z
    # The edge (a jump of 1 m, above 10 z / f = 0.1 m) is between columns 9 and 10: only they mix.
    assert changed[:, 9:11].all() and not changed[:, :9].any() and not changed[:, 11:].any()
    assert ((out[changed] > 1.0) & (out[changed] < 2.0)).all()
    np.testing.assert_array_equal(flying_pixels(z, valid, 100.0, 0.0, np.random.default_rng(0)), z)
    valid[:, 10:] = False  # no valid neighbour across: no edge
    np.testing.assert_array_equal(flying_pixels(z, valid, 100.0, 1.0, np.random.default_rng(0)), z)


def test_drop_blobs():
    depth = np.full((64, 64), 1000, np.uint16)
    depth[:8] = 0
    out = drop_blobs(depth, 0.25, np.random.default_rng(0))
    dropped = (out == 0) & (depth > 0)
    assert dropped.sum() == round(0.25 * 56 * 64) and (out[out > 0] == 1000).all() and (depth[8:] == 1000).all()
    gone = np.pad(out == 0, 1, constant_values=True)
    inner = gone[:-2, 1:-1] & gone[2:, 1:-1] & gone[1:-1, :-2] & gone[1:-1, 2:]
    assert inner[dropped].mean() > 0.2  # blobs: as salt, about 0.25^4 of them would be
    assert drop_blobs(depth, 1e-6, np.random.default_rng(0)) is depth  # nothing to drop


def test_rectangle_and_box_mesh():
    verts, faces = rectangle(np.array([1.0, 2.0]), np.array([4.0, 2.0]), -0.5)
    np.testing.assert_allclose(verts.min(0), [-1.0, 1.0, -0.5])
    np.testing.assert_allclose(verts.max(0), [3.0, 3.0, -0.5])
    tri = verts[faces]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    np.testing.assert_allclose(normals / np.linalg.norm(normals, axis=1, keepdims=True), [[0, 0, 1]] * 2)
    assert 0.5 * np.linalg.norm(normals, axis=1).sum() == pytest.approx(8.0)
    bounds = box_bounds(np.array([3.0, -1.0]), np.array([1.0, 2.0, 3.0]), 0.5)
    np.testing.assert_allclose(bounds, [[2.5, -2.0, 0.5], [3.5, 0.0, 3.5]])
    verts, faces = box_mesh(bounds)
    assert verts.shape == (8, 3) and faces.shape == (12, 3)
    tri = verts[faces]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert (np.einsum("ij,ij->i", normals, tri.mean(1) - bounds.mean(0)) > 0).all()  # outward
    volume = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6  # divergence theorem
    assert volume == pytest.approx(1.0 * 2.0 * 3.0)


def test_place_distractor(verts, camera):
    v = verts.double().numpy()
    lo, hi = v.min(0), v.max(0)
    centre, table, size = 0.5 * (lo[:2] + hi[:2]), np.array([24.0, 24.0]), np.array([0.8, 0.8, 1.0])
    k, w2c = camera.intrinsics[0].double().numpy(), camera.world_to_camera[0].double().numpy()
    c = place_distractor(np.random.default_rng(0), lo, hi, centre, table, size, 0.0, k, w2c, 160, 120)
    half, gap = size[:2] / 2, 0.2
    assert ((c + half + gap < lo[:2]) | (c - half - gap > hi[:2])).any()  # clear of the towel
    px, z = project(box_mesh(box_bounds(c, size, 0.0))[0], k, w2c)
    assert (z > 0).all() and (px >= -0.5).all() and (px[:, 0] <= 159.5).all() and (px[:, 1] <= 119.5).all()
    np.testing.assert_array_equal(c, place_distractor(np.random.default_rng(0), lo, hi, centre, table, size, 0.0, k, w2c,
                                                      160, 120))
    near = _top_camera(1.0)  # sees 1 x 0.7 units of the towel: no room for the box beside it
    with pytest.warns(UserWarning, match="no position beside the cloth"):
        place_distractor(np.random.default_rng(0), lo, hi, centre, table, size, 0.0, near.intrinsics[0].double().numpy(),
                         near.world_to_camera[0].double().numpy(), 160, 120)


def test_project():
    k = np.array([[100.0, 0.0, 80.0], [0.0, 100.0, 60.0], [0.0, 0.0, 1.0]])
    w2c = np.eye(4)
    w2c[2, 3] = 5.0  # the world origin 5 in front of the camera
    px, z = project(np.array([[0.0, 0.0, 0.0], [1.0, -0.5, 5.0]]), k, w2c)
    np.testing.assert_allclose(z, [5.0, 10.0])
    np.testing.assert_allclose(px, [[80.0, 60.0], [90.0, 55.0]])


def test_wood():
    x, y = np.zeros(200), np.linspace(0.0, 4.0, 200)
    rgb = wood(x, y, 4.0)
    assert rgb.shape == (200, 3)
    base = np.array([0.62, 0.45, 0.28])
    ratio = rgb / base
    np.testing.assert_allclose(ratio, ratio[:, :1].repeat(3, 1))  # one brown, shaded
    assert ratio.min() >= 0.82 - 1e-12 and ratio.max() <= 1.0 + 1e-12 and ratio.std() > 0.03  # grain bands along y


def test_importable_where_they_were():
    """The sensor model and the scene's labels live in their own modules; sft.rgbd.sensor still gives them."""
    import sft.rgbd.sensor
    import sft.rgbd.sensor_noise
    import sft.rgbd.sensor_scene

    assert sft.rgbd.sensor.SensorModel is sft.rgbd.sensor_noise.SensorModel
    assert sft.rgbd.sensor.LABELS is sft.rgbd.sensor_scene.LABELS
    assert set(sft.rgbd.sensor.__all__) == {"LABELS", "SensorModel", "SensorView", "render_sensor_view", "save_sensor_view"}
