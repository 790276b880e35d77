from __future__ import annotations

import json

import numpy as np
import pytest
import torch

import sft
from sft.errors import InputError


def _reference_project(camera: sft.Camera, points: torch.Tensor) -> torch.Tensor:
    """Textbook pinhole projection, one point at a time."""
    out = torch.empty(points.shape[:-1] + (2,), dtype=torch.float64)
    for b in range(points.shape[0]):
        k = camera.intrinsics[b].double()
        rt = camera.world_to_camera[b].double()
        for i in range(points.shape[1]):
            xc = rt[:3, :3] @ points[b, i].double() + rt[:3, 3]
            out[b, i, 0] = k[0, 0] * xc[0] / xc[2] + k[0, 2]
            out[b, i, 1] = k[1, 1] * xc[1] / xc[2] + k[1, 2]
    return out


class TestCamera:
    def test_look_at_axes(self):
        cam = sft.Camera.look_at(eye=(0.0, -5.0, 5.0), target=(0.0, 0.0, 0.0), width=64, height=48, fov_deg=60.0)
        rot = cam.world_to_camera[0, :3, :3]
        assert torch.allclose(rot @ rot.T, torch.eye(3), atol=1e-6)
        assert torch.allclose(cam.center[0], torch.tensor([0.0, -5.0, 5.0]), atol=1e-5)
        uv = cam.project(torch.tensor([[[0.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]]))[0]
        assert torch.allclose(uv[0], torch.tensor([31.5, 23.5]), atol=1e-4)  # target at the image centre
        assert uv[1, 1] < uv[0, 1]  # farther along +y (away from the camera) is higher in the image
        assert uv[2, 0] > uv[0, 0]  # +x is to the right
        assert float(cam.intrinsics[0, 0, 0]) == pytest.approx(32.0 / np.tan(np.radians(30.0)))

    def test_project_matches_reference(self, oblique_camera):
        cams = sft.Camera.stack([oblique_camera, sft.Camera.look_at(eye=(3.0, 1.0, 4.0), width=80, height=60)])
        pts = torch.randn(2, 7, 3, generator=torch.Generator().manual_seed(0))
        assert torch.allclose(cams.project(pts).double(), _reference_project(cams, pts), atol=1e-3)

    def test_unproject_round_trip(self, oblique_camera):
        # points in front of the camera (kornia's projection loses digits for points near its plane)
        pts = torch.randn(1, 20, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
        cam = oblique_camera.to(dtype=torch.float64)
        depth = cam.world_to_camera_points(pts)[..., 2]
        back = cam.unproject(cam.project(pts), depth)
        assert back.dtype == torch.float64
        assert torch.allclose(back, pts, atol=1e-8)

    def test_depth_to_points(self, oblique_camera):
        cam = oblique_camera.to(dtype=torch.float64)
        depth = torch.rand(1, 1, 60, 80, dtype=torch.float64) + 2.0
        pts = cam.depth_to_points(depth)
        pix = cam.pixel_grid().reshape(1, -1, 2)
        ref = cam.unproject(pix, depth.reshape(1, -1))
        assert torch.allclose(pts.reshape(1, -1, 3), ref, atol=1e-9)

    def test_cardinality(self, oblique_camera):
        cams = sft.Camera.stack([oblique_camera, oblique_camera, oblique_camera])
        assert len(cams) == 3 and len(cams[1]) == 1 and len(cams[-1]) == 1 and len(cams[0:2]) == 2
        assert cams.pinhole.batch_size == 3

    def test_to(self, oblique_camera):
        # Nothing to change: the same cameras (a loop calling it pays no copy nor check); a dtype
        # change: new matrices, the same cameras.
        assert oblique_camera.to() is oblique_camera
        assert oblique_camera.to(device="cpu", dtype=torch.float32) is oblique_camera
        wide = oblique_camera.to(dtype=torch.float64)
        assert wide is not oblique_camera and wide.intrinsics.dtype == torch.float64
        torch.testing.assert_close(wide.intrinsics.float(), oblique_camera.intrinsics)
        assert (wide.width, wide.height) == (oblique_camera.width, oblique_camera.height)

    def test_exception(self):
        k = torch.eye(3)
        with pytest.raises(ValueError, match=r"intrinsics must have shape \(B, 3, 3\)"):
            sft.Camera(torch.eye(4), width=4, height=4)
        with pytest.raises(ValueError, match="rigid transform"):
            sft.Camera(k, torch.diag(torch.tensor([2.0, 1.0, 1.0, 1.0])), width=4, height=4)
        with pytest.raises(ValueError, match="focal lengths must be positive"):
            sft.Camera(torch.diag(torch.tensor([-1.0, 1.0, 1.0])), width=4, height=4)
        with pytest.raises(ValueError, match="positive integers"):
            sft.Camera(k, width=0, height=4)
        with pytest.raises(ValueError, match="parallel to `up`"):
            sft.Camera.look_at(eye=(0.0, 0.0, 5.0), target=(0.0, 0.0, 0.0))
        with pytest.raises(ValueError, match=r"points must have shape \(1, N, 3\)"):
            sft.Camera(k, width=4, height=4).project(torch.zeros(5, 3))
        with pytest.raises(ValueError, match="share one image size"):
            sft.Camera.stack([sft.Camera(k, width=4, height=4), sft.Camera(k, width=5, height=4)])


class TestJSON:
    def test_round_trip(self, tmp_path, oblique_camera):
        path = oblique_camera.save(tmp_path / "camera.json", extra={"depth_scale": 500.0})
        data = json.loads(path.read_text())
        assert data["depth_scale"] == 500.0 and data["width"] == 80 and data["height"] == 60
        back = sft.Camera.load(path)
        assert torch.allclose(back.intrinsics, oblique_camera.intrinsics)
        assert torch.allclose(back.world_to_camera, oblique_camera.world_to_camera, atol=1e-7)

    def test_open3d_intrinsics(self, tmp_path):
        from sft._open3d import o3d

        intr = o3d.camera.PinholeCameraIntrinsic(640, 480, 600.0, 610.0, 319.5, 239.0)
        o3d.io.write_pinhole_camera_intrinsic(str(tmp_path / "o3d.json"), intr)
        cam = sft.Camera.load(tmp_path / "o3d.json")
        assert (cam.width, cam.height) == (640, 480)
        assert cam.intrinsics[0].tolist() == [[600.0, 0.0, 319.5], [0.0, 610.0, 239.0], [0.0, 0.0, 1.0]]
        assert torch.equal(cam.world_to_camera[0], torch.eye(4))

    def test_open3d_write(self, tmp_path, oblique_camera):
        from sft._open3d import o3d

        oblique_camera.save(tmp_path / "o3d.json", format="open3d")
        intr = o3d.io.read_pinhole_camera_intrinsic(str(tmp_path / "o3d.json"))
        assert (intr.width, intr.height) == (80, 60)
        assert np.allclose(intr.intrinsic_matrix, oblique_camera.intrinsics[0].numpy())
        with pytest.raises(ValueError, match="format must be"):
            oblique_camera.save(tmp_path / "x.json", format="colmap")

    def test_exception(self, tmp_path):
        with pytest.raises(InputError, match="no such camera file"):
            sft.Camera.load(tmp_path / "none.json")
        (tmp_path / "bad.json").write_text("{not json")
        with pytest.raises(InputError, match="bad.json: not valid JSON"):
            sft.Camera.load(tmp_path / "bad.json")
        (tmp_path / "partial.json").write_text(json.dumps({"width": 4, "height": 4, "fx": 1.0}))
        with pytest.raises(InputError, match=r"partial.json: missing camera field\(s\) \['fy', 'cx', 'cy'\]"):
            sft.Camera.load(tmp_path / "partial.json")
        (tmp_path / "text.json").write_text(json.dumps({"width": 4, "height": 4, "fx": "a", "fy": 1, "cx": 1, "cy": 1}))
        with pytest.raises(InputError, match="must be numbers"):
            sft.Camera.load(tmp_path / "text.json")
