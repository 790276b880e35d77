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
from sft.rgbd.sensor import (
    LABELS,
    SensorModel,
    SensorView,
    render_sensor_view,
    save_sensor_view,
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
