from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch

import sft
from sft.errors import InputError
from sft.observation import normals_from_depth
from sft.render import render_template


@pytest.fixture
def rendered(small_template, oblique_camera) -> sft.Observation:
    v = small_template.verts.clone()
    v[:, 2] = 0.3 * torch.sin(2.0 * v[:, 0])
    out = render_template(small_template, oblique_camera, v)
    return sft.Observation(rgb=out.rgb[0], depth=out.depth[0], normals=out.normals[0], mask=out.mask[0], camera=oblique_camera)


class TestRoundTrip:
    def test_png(self, tmp_path, rendered):
        rendered.save(tmp_path / "obs")
        back = sft.Observation.load(tmp_path / "obs")
        assert torch.equal(back.mask, rendered.mask)
        assert float((back.depth - rendered.depth).abs().max()) <= 0.5 / rendered.depth_scale + 1e-6
        assert float((back.rgb - rendered.rgb).abs().max()) <= 0.5 / 255 + 1e-6
        on = rendered.mask[0]
        cos = (back.normals * rendered.normals).sum(0)[on]
        assert float(cos.min()) > np.cos(np.radians(1.0))  # 8-bit normals: within a degree
        assert torch.allclose(back.camera.world_to_camera, rendered.camera.world_to_camera, atol=1e-6)

    def test_npy_depth_is_exact(self, tmp_path, rendered):
        rendered.save(tmp_path / "obs", depth_format="npy")
        assert not (tmp_path / "obs" / "depth.png").exists()
        back = sft.Observation.load(tmp_path / "obs")
        assert torch.equal(back.depth, rendered.depth)

    @pytest.mark.parametrize("value, message", [(0, "mask is empty"), (255, "covers the whole image")])
    def test_useless_mask(self, tmp_path, rendered, value, message):
        import cv2

        rendered.save(tmp_path / "obs")
        cv2.imwrite(str(tmp_path / "obs" / "mask.png"), np.full((rendered.height, rendered.width), value, np.uint8))
        with pytest.raises(sft.InputError, match=message):
            sft.Observation.load(tmp_path / "obs")

    def test_missing_mask_and_normals(self, tmp_path, rendered):
        rendered.save(tmp_path / "obs")
        (tmp_path / "obs" / "mask.png").unlink()
        (tmp_path / "obs" / "normals.png").unlink()
        back = sft.Observation.load(tmp_path / "obs")
        assert torch.equal(back.mask, rendered.depth > 0)
        known = back.normals.abs().sum(0) > 0
        assert known.sum() > 0.5 * rendered.mask.sum()
        cos = (back.normals * rendered.normals).sum(0)[known]
        assert float(torch.rad2deg(torch.acos(cos.clamp(-1, 1))).median()) < 3.0


class TestNormalsFromDepth:
    def test_plane(self):
        # A fronto-parallel plane tilted about x: z = 4 + 0.5 y in the camera frame.
        cam = sft.Camera.from_params(fx=50.0, fy=50.0, cx=15.5, cy=15.5, width=32, height=32).to(dtype=torch.float64)
        ys = (torch.arange(32, dtype=torch.float64) - 15.5) / 50.0
        # on the ray (x, y, 1) z: z = 4 + 0.5 y z  =>  z = 4 / (1 - 0.5 y)
        z = (4.0 / (1.0 - 0.5 * ys))[:, None].expand(32, 32)
        n = normals_from_depth(z[None, None], cam)[0]
        expected = torch.tensor([0.0, 0.5, -1.0], dtype=torch.float64) / np.sqrt(1.25)
        inner = n[:, 2:-2, 2:-2].reshape(3, -1).T
        assert torch.allclose(inner, expected.expand_as(inner), atol=1e-6)
        assert (n[:, 0] == 0).all()  # the border has no full neighbourhood

    def test_exception(self, oblique_camera):
        with pytest.raises(ValueError, match=r"depth must have shape \(B, 1, H, W\)"):
            normals_from_depth(torch.zeros(60, 80), oblique_camera)


class TestBadFolder:
    @pytest.fixture
    def folder(self, tmp_path, rendered):
        return rendered.save(tmp_path / "obs")

    def test_missing(self, tmp_path):
        with pytest.raises(InputError, match="no such observation folder"):
            sft.Observation.load(tmp_path / "nothing")

    def test_8bit_depth(self, folder):
        cv2.imwrite(str(folder / "depth.png"), np.zeros((60, 80), np.uint8))
        with pytest.raises(InputError, match="depth.png: expected a 16-bit image, got uint8"):
            sft.Observation.load(folder)

    def test_size_mismatch(self, folder):
        cv2.imwrite(str(folder / "rgb.png"), np.zeros((30, 40, 3), np.uint8))
        with pytest.raises(InputError, match="rgb.png: image is 40 x 30 but camera.json says 80 x 60"):
            sft.Observation.load(folder)

    def test_nan_depth(self, folder):
        (folder / "depth.png").unlink()
        d = np.ones((60, 80), np.float32)
        d[3, 4] = np.nan
        np.save(folder / "depth.npy", d)
        with pytest.raises(InputError, match="depth.npy: depth holds NaN or inf"):
            sft.Observation.load(folder)

    def test_corrupt_png(self, folder):
        data = (folder / "rgb.png").read_bytes()
        (folder / "rgb.png").write_bytes(data[: len(data) // 3])
        with pytest.raises(InputError, match="rgb.png: cannot decode"):
            sft.Observation.load(folder)

    def test_camera_missing_field(self, folder):
        cam = json.loads((folder / "camera.json").read_text())
        del cam["fx"]
        (folder / "camera.json").write_text(json.dumps(cam))
        with pytest.raises(InputError, match=r"camera.json: missing camera field\(s\) \['fx'\]"):
            sft.Observation.load(folder)

    def test_no_depth(self, folder):
        (folder / "depth.png").unlink()
        with pytest.raises(InputError, match="no depth.png or depth.npy"):
            sft.Observation.load(folder)

    def test_depth_overflow_on_save(self, tmp_path, rendered):
        far = sft.Observation(rgb=rendered.rgb, depth=rendered.depth * 100, normals=rendered.normals, mask=rendered.mask,
                              camera=rendered.camera)
        with pytest.raises(ValueError, match="overflows 16 bits"):
            far.save(tmp_path / "far")

    def test_constructor_checks(self, rendered):
        with pytest.raises(ValueError, match=r"rgb must have shape \(3, 60, 80\)"):
            sft.Observation(rgb=rendered.rgb[:, :10], depth=rendered.depth, normals=rendered.normals, mask=rendered.mask, camera=rendered.camera)
        with pytest.raises(ValueError, match="depth must be finite"):
            sft.Observation(rgb=rendered.rgb, depth=rendered.depth * float("nan"), normals=rendered.normals, mask=rendered.mask, camera=rendered.camera)


def test_example_loads():
    obs = sft.Observation.load(sft.example_path("towel-fold"))
    assert obs.rgb.shape == (3, 128, 128) and obs.mask.any()
    gt = sft.Template.load(sft.example_path("towel-fold") / "gt_mesh.obj")
    assert gt.verts.shape == (651, 3)


class TestFillDepthHoles:
    def test_holes_in_a_tilted_plane(self):
        """A plane's depth with blobs dropped inside the mask: they are filled close to the plane,
        their normals close to its normal, and nothing else changes."""
        from sft.camera import Camera
        from sft.observation import fill_depth_holes

        h = w = 64
        k = torch.tensor([[60.0, 0.0, 31.5], [0.0, 60.0, 31.5], [0.0, 0.0, 1.0]])
        camera = Camera(k, None, width=w, height=h)
        ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")
        # z = 2 + 0.2 X (a plane tilted about the y axis), solved along each pixel's ray.
        x_ray = (xs - 31.5) / 60.0
        plane = 2.0 / (1.0 - 0.2 * x_ray)
        mask = torch.zeros(h, w, dtype=torch.bool)
        mask[8:56, 8:56] = True
        holes = torch.zeros_like(mask)
        holes[20:28, 20:30] = True
        holes[40:46, 50:56] = True  # at the mask's edge: filled from the cloth side only
        depth = torch.where(mask & ~holes, plane, torch.zeros_like(plane))[None]
        obs = sft.Observation.from_images(torch.rand(3, h, w), depth, camera, mask=mask[None])
        filled = fill_depth_holes(obs)
        assert bool((filled.depth[0][holes] > 0).all())
        assert float((filled.depth[0] - plane)[holes].abs().max()) < 0.01 * 2.0
        assert torch.equal(filled.depth[0][~holes], obs.depth[0][~holes])
        assert torch.equal(filled.rgb, obs.rgb) and torch.equal(filled.mask, obs.mask)
        truth = normals_from_depth(plane[None, None], camera)[0]
        inner = torch.zeros_like(holes)
        inner[21:27, 21:29] = True
        cos = (filled.normals * truth).sum(0)[inner]
        assert float(cos.min()) > np.cos(np.radians(6.0))  # inpainting is not exactly linear
        unchanged = mask & ~holes
        unchanged[15:35, 15:35] = False
        unchanged[35:52, 45:56] = False  # away from the holes (where eroded normals were 0)
        assert torch.equal(filled.normals[:, unchanged], obs.normals[:, unchanged])

    def test_no_holes_returns_the_observation(self, rendered):
        from sft.observation import fill_depth_holes

        assert fill_depth_holes(rendered) is rendered
