"""Pinhole cameras in the OpenCV convention, batched, backed by kornia's ``PinholeCamera``.

Convention: camera x right, y down, z forward; pixel centres at integer coordinates (pixel (0, 0)
covers [-0.5, 0.5]^2); depth is z-depth. ``world_to_camera`` maps world points to the camera frame:
``X_cam = R X_world + t``.

JSON (``camera.json`` of an observation folder)::

    {"width": 128, "height": 128, "fx": 150.0, "fy": 150.0, "cx": 63.5, "cy": 63.5,
     "depth_scale": 1000.0, "world_to_camera": [[...4 x 4...]]}

Open3D's ``PinholeCameraIntrinsic`` JSON (``width``, ``height``, column-major ``intrinsic_matrix``)
is read too; without extrinsics the world frame is the camera frame.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Sequence

import torch
from kornia.geometry.camera import PinholeCamera

from sft.errors import InputError
from sft.io import atomic_write_text, read_json

__all__ = ["Camera"]

_REQUIRED_FIELDS = ("width", "height", "fx", "fy", "cx", "cy")


class Camera:
    """A batch of B pinhole cameras sharing one image size.

    Args:
        intrinsics: (B, 3, 3) or (3, 3) matrices ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``.
        world_to_camera: (B, 4, 4) or (4, 4) rigid transforms; identity when omitted.
        width, height: image size in pixels.

    Example:
        >>> cam = Camera.look_at(eye=(0.0, -6.0, 8.0), target=(0.0, 0.0, 0.0), width=128, height=128, fov_deg=50.0)
        >>> uv = cam.project(torch.zeros(1, 1, 3))  # the target lands on the image centre
        >>> [round(float(x), 3) for x in uv[0, 0]]
        [63.5, 63.5]
    """

    def __init__(self, intrinsics: torch.Tensor, world_to_camera: torch.Tensor | None = None, *, width: int, height: int):
        intrinsics = torch.as_tensor(intrinsics)
        if not intrinsics.is_floating_point():
            intrinsics = intrinsics.float()
        if intrinsics.ndim == 2:
            intrinsics = intrinsics[None]
        if intrinsics.ndim != 3 or intrinsics.shape[1:] != (3, 3):
            raise InputError(f"intrinsics must have shape (B, 3, 3) or (3, 3), got {tuple(intrinsics.shape)}")
        if world_to_camera is None:
            world_to_camera = torch.eye(4, dtype=intrinsics.dtype, device=intrinsics.device).expand(len(intrinsics), 4, 4)
        world_to_camera = torch.as_tensor(world_to_camera, dtype=intrinsics.dtype, device=intrinsics.device)
        if world_to_camera.ndim == 2:
            world_to_camera = world_to_camera[None]
        if world_to_camera.ndim != 3 or world_to_camera.shape[1:] != (4, 4):
            raise InputError(f"world_to_camera must have shape (B, 4, 4) or (4, 4), got {tuple(world_to_camera.shape)}")
        if world_to_camera.shape[0] != intrinsics.shape[0]:
            raise InputError(
                f"intrinsics and world_to_camera batch sizes differ: {intrinsics.shape[0]} vs {world_to_camera.shape[0]}"
            )
        if int(width) != width or int(height) != height or width < 1 or height < 1:
            raise InputError(f"width and height must be positive integers, got {width} x {height}")
        if not torch.isfinite(intrinsics).all() or not torch.isfinite(world_to_camera).all():
            raise InputError("camera matrices must be finite")
        fx, fy = intrinsics[:, 0, 0], intrinsics[:, 1, 1]
        if (fx <= 0).any() or (fy <= 0).any():
            raise InputError(f"focal lengths must be positive, got fx={fx.tolist()}, fy={fy.tolist()}")
        rot = world_to_camera[:, :3, :3].double()
        eye = torch.eye(3, dtype=torch.float64, device=rot.device)
        if (rot @ rot.transpose(1, 2) - eye).abs().max() > 1e-4 or (torch.linalg.det(rot) < 0).any():
            raise InputError("world_to_camera must be a rigid transform (its 3 x 3 block a rotation)")
        self.intrinsics = intrinsics.contiguous()
        self.world_to_camera = world_to_camera.contiguous()
        self.width = int(width)
        self.height = int(height)

    # ----------------------------------------------------------------- constructors
    @classmethod
    def from_params(
        cls, *, fx: float, fy: float, cx: float, cy: float, width: int, height: int, world_to_camera=None
    ) -> Camera:
        """One camera from focal lengths and principal point (pixels)."""
        k = torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=torch.float32)
        return cls(k, world_to_camera, width=width, height=height)

    @classmethod
    def look_at(
        cls,
        eye: Sequence[float] | torch.Tensor,
        target: Sequence[float] | torch.Tensor = (0.0, 0.0, 0.0),
        *,
        up: Sequence[float] = (0.0, 0.0, 1.0),
        width: int = 128,
        height: int = 128,
        fov_deg: float = 50.0,
    ) -> Camera:
        """Cameras at ``eye`` (B, 3) or (3,) looking at ``target``, with the world ``up`` pointing up in
        the image. ``fov_deg`` is the horizontal field of view; pixels are square and the principal
        point is the image centre."""
        eye_t = torch.as_tensor(eye, dtype=torch.float32).reshape(-1, 3)
        target_t = torch.as_tensor(target, dtype=torch.float32).reshape(-1, 3).expand_as(eye_t)
        up_t = torch.as_tensor(up, dtype=torch.float32).reshape(1, 3).expand_as(eye_t)
        if not 0.0 < fov_deg < 180.0:
            raise InputError(f"fov_deg must be in (0, 180), got {fov_deg}")
        forward = target_t - eye_t
        if (forward.norm(dim=-1) < 1e-9).any():
            raise InputError("eye and target must differ")
        z = forward / forward.norm(dim=-1, keepdim=True)
        x = torch.linalg.cross(z, up_t)
        if (x.norm(dim=-1) < 1e-6).any():
            raise InputError("the viewing direction is parallel to `up`; choose another up vector")
        x = x / x.norm(dim=-1, keepdim=True)
        y = torch.linalg.cross(z, x)  # image y points down, away from `up`
        rot = torch.stack([x, y, z], dim=1)  # rows are the camera axes in world coordinates
        w2c = torch.eye(4).repeat(len(eye_t), 1, 1)
        w2c[:, :3, :3] = rot
        w2c[:, :3, 3] = -(rot @ eye_t[..., None])[..., 0]
        f = 0.5 * width / math.tan(math.radians(fov_deg) / 2.0)
        k = torch.tensor([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])
        return cls(k.expand(len(eye_t), 3, 3), w2c, width=width, height=height)

    # ----------------------------------------------------------------- batch handling
    def __len__(self) -> int:
        return int(self.intrinsics.shape[0])

    def __getitem__(self, index: int | slice) -> Camera:
        if isinstance(index, int):
            index = slice(index, index + 1 if index != -1 else None)
        return Camera(self.intrinsics[index], self.world_to_camera[index], width=self.width, height=self.height)

    @staticmethod
    def stack(cameras: Sequence[Camera]) -> Camera:
        """Concatenate cameras of one image size into one batch."""
        if not cameras:
            raise ValueError("need at least one camera to stack")
        sizes = {(c.width, c.height) for c in cameras}
        if len(sizes) != 1:
            raise InputError(f"cameras must share one image size to be stacked, got {sorted(sizes)}")
        return Camera(
            torch.cat([c.intrinsics for c in cameras]),
            torch.cat([c.world_to_camera for c in cameras]),
            width=cameras[0].width,
            height=cameras[0].height,
        )

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> Camera:
        """The cameras with their matrices on ``device`` in ``dtype`` (None: unchanged); ``self``
        when both already are (as ``torch.Tensor.to``), so that a loop calling it pays nothing."""
        target = None if device is None else torch.device(device)
        same_device = target is None or (target.type == self.device.type and target.index in (None, self.device.index))
        if same_device and (dtype is None or dtype == self.intrinsics.dtype):
            return self
        return Camera(
            self.intrinsics.to(device=device, dtype=dtype),
            self.world_to_camera.to(device=device, dtype=dtype),
            width=self.width,
            height=self.height,
        )

    def scaled(self, scale: float, *, width: int, height: int) -> Camera:
        """The same cameras for images resampled by ``scale`` to ``width`` x ``height``: the focal
        lengths times ``scale`` and the principal point moved so that pixel centres stay at integer
        coordinates, ``c' = (c + 1/2) scale - 1/2``; the pose is kept. Computed in the cameras' dtype.

        Raises:
            InputError: a scale that is not positive, or a size under one pixel.
        """
        if not (isinstance(scale, (int, float)) and scale > 0) or width < 1 or height < 1:
            raise InputError(f"scale must be positive and the size at least 1 x 1, got {scale!r}, {width} x {height}")
        k = self.intrinsics.clone()
        k[:, :2, :2] *= scale
        k[:, :2, 2] = (k[:, :2, 2] + 0.5) * scale - 0.5
        return Camera(k, self.world_to_camera, width=width, height=height)

    @property
    def device(self) -> torch.device:
        return self.intrinsics.device

    @property
    def dtype(self) -> torch.dtype:
        return self.intrinsics.dtype

    # ----------------------------------------------------------------- geometry
    @property
    def pinhole(self) -> PinholeCamera:
        """The kornia ``PinholeCamera`` of this batch (4 x 4 intrinsics, extrinsics = world_to_camera)."""
        b = len(self)
        k4 = torch.eye(4, dtype=self.dtype, device=self.device).repeat(b, 1, 1)
        k4[:, :3, :3] = self.intrinsics
        h = torch.full((b,), float(self.height), dtype=self.dtype, device=self.device)
        w = torch.full((b,), float(self.width), dtype=self.dtype, device=self.device)
        return PinholeCamera(k4, self.world_to_camera, h, w)

    @property
    def camera_to_world(self) -> torch.Tensor:
        """(B, 4, 4) inverse of ``world_to_camera``, computed in closed form (rigid)."""
        rot_t = self.world_to_camera[:, :3, :3].transpose(1, 2)
        out = torch.eye(4, dtype=self.dtype, device=self.device).repeat(len(self), 1, 1)
        out[:, :3, :3] = rot_t
        out[:, :3, 3] = -(rot_t @ self.world_to_camera[:, :3, 3:])[..., 0]
        return out

    @property
    def center(self) -> torch.Tensor:
        """(B, 3) camera centres in world coordinates."""
        return self.camera_to_world[:, :3, 3]

    def world_to_camera_points(self, points: torch.Tensor) -> torch.Tensor:
        """Points (B, N, 3) in the world frame -> (B, N, 3) in the camera frame."""
        _check_points(points, len(self), 3, "points")
        w2c = self.world_to_camera.to(points.dtype)
        return points @ w2c[:, :3, :3].transpose(1, 2) + w2c[:, None, :3, 3]

    def project(self, points: torch.Tensor) -> torch.Tensor:
        """World points (B, N, 3) -> pixel coordinates (B, N, 2), through kornia's ``PinholeCamera``."""
        _check_points(points, len(self), 3, "points")
        return self.to(dtype=points.dtype).pinhole.project(points)

    def unproject(self, pixels: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        """Pixels (B, N, 2) with z-depth (B, N) or (B, N, 1) -> world points (B, N, 3).

        Closed form (``K^-1`` and the rigid inverse) rather than kornia's general 4 x 4 inverse,
        which loses precision, even in float64.
        """
        _check_points(pixels, len(self), 2, "pixels")
        if depth.ndim == 2:
            depth = depth[..., None]
        if depth.shape != pixels.shape[:-1] + (1,):
            raise ValueError(f"depth must have shape {tuple(pixels.shape[:-1])} or with a trailing 1, got {tuple(depth.shape)}")
        k = self.intrinsics.to(pixels.dtype)
        x = (pixels[..., 0] - k[:, None, 0, 2]) / k[:, None, 0, 0]
        y = (pixels[..., 1] - k[:, None, 1, 2]) / k[:, None, 1, 1]
        cam = torch.stack([x, y, torch.ones_like(x)], dim=-1) * depth
        c2w = self.camera_to_world.to(pixels.dtype)
        return cam @ c2w[:, :3, :3].transpose(1, 2) + c2w[:, None, :3, 3]

    def pixel_grid(self, *, dtype: torch.dtype | None = None) -> torch.Tensor:
        """(H, W, 2) pixel-centre coordinates (x, y) of the image, OpenCV convention."""
        dtype = dtype or self.dtype
        ys, xs = torch.meshgrid(
            torch.arange(self.height, dtype=dtype, device=self.device),
            torch.arange(self.width, dtype=dtype, device=self.device),
            indexing="ij",
        )
        return torch.stack([xs, ys], dim=-1)

    def depth_to_points(self, depth: torch.Tensor, *, frame: str = "world") -> torch.Tensor:
        """Back-project z-depth images (B, 1, H, W) to points (B, H, W, 3) in {'world', 'camera'} frame.

        Invalid pixels (depth 0) come back as the camera centre (world) or zero (camera); mask them.
        """
        if depth.ndim != 4 or depth.shape[1] != 1 or depth.shape[2:] != (self.height, self.width):
            raise ValueError(f"depth must have shape (B, 1, {self.height}, {self.width}), got {tuple(depth.shape)}")
        if frame not in ("world", "camera"):
            raise ValueError(f"frame must be 'world' or 'camera', got {frame!r}")
        if len(depth) != len(self):
            raise ValueError(f"depth batch {len(depth)} does not match {len(self)} cameras")
        b = len(depth)
        # In the camera frame the extrinsics are the identity.
        cam = self if frame == "world" else Camera(self.intrinsics, None, width=self.width, height=self.height)
        pixels = self.pixel_grid(dtype=depth.dtype).reshape(1, -1, 2).expand(b, -1, -1)
        return cam.unproject(pixels, depth.reshape(b, -1)).reshape(b, self.height, self.width, 3)

    # ----------------------------------------------------------------- JSON
    def to_dict(self, index: int = 0) -> dict:
        k = self.intrinsics[index].double()
        return {
            "width": self.width,
            "height": self.height,
            "fx": float(k[0, 0]),
            "fy": float(k[1, 1]),
            "cx": float(k[0, 2]),
            "cy": float(k[1, 2]),
            "world_to_camera": self.world_to_camera[index].double().tolist(),
        }

    @classmethod
    def from_dict(cls, data: dict, *, source: str = "camera") -> Camera:
        """Our JSON format or Open3D's ``PinholeCameraIntrinsic`` JSON (see the module docstring)."""
        if not isinstance(data, dict):
            raise InputError(f"{source}: expected a JSON object, got {type(data).__name__}")
        if "intrinsic_matrix" in data:  # Open3D: column-major 3 x 3
            m = data["intrinsic_matrix"]
            if not isinstance(m, list) or len(m) != 9:
                raise InputError(f"{source}: 'intrinsic_matrix' must be a list of 9 numbers")
            data = {**data, "fx": m[0], "fy": m[4], "cx": m[6], "cy": m[7]}
        missing = [f for f in _REQUIRED_FIELDS if f not in data]
        if missing:
            raise InputError(f"{source}: missing camera field(s) {missing}; expected {list(_REQUIRED_FIELDS)}")
        try:
            values = {f: float(data[f]) for f in _REQUIRED_FIELDS}
            w2c = data.get("world_to_camera")
            w2c = None if w2c is None else torch.tensor(w2c, dtype=torch.float64)
        except (TypeError, ValueError, OverflowError) as exc:
            raise InputError(f"{source}: camera fields must be numbers ({exc})") from None
        for f in ("width", "height"):
            if not (values[f].is_integer() and values[f] >= 1):  # NaN and inf are not integers
                raise InputError(f"{source}: {f} must be a positive integer, got {data[f]!r}")
        try:
            return cls.from_params(
                fx=values["fx"], fy=values["fy"], cx=values["cx"], cy=values["cy"],
                width=int(values["width"]), height=int(values["height"]),
                world_to_camera=None if w2c is None else w2c.float(),
            )
        except ValueError as exc:
            raise InputError(f"{source}: {exc}") from None

    def save(self, path: str | os.PathLike, *, index: int = 0, extra: dict | None = None, format: str = "sft") -> Path:
        """Write camera ``index`` as JSON, atomically.

        Args:
            format: {'sft', 'open3d'}. ``'sft'`` is our format (plus ``extra`` fields such as
                ``depth_scale``); ``'open3d'`` is ``PinholeCameraIntrinsic`` JSON (intrinsics only).
        """
        if format == "sft":
            data = self.to_dict(index)
            data.update(extra or {})
        elif format == "open3d":
            k = self.intrinsics[index].double()
            data = {"width": self.width, "height": self.height, "intrinsic_matrix": k.T.reshape(-1).tolist()}
        else:
            raise InputError(f"format must be 'sft' or 'open3d', got {format!r}")
        return atomic_write_text(path, json.dumps(data, indent=2) + "\n")

    @classmethod
    def load(cls, path: str | os.PathLike) -> Camera:
        return cls.from_dict(read_json(path, "camera file"), source=str(path))

    def __repr__(self) -> str:
        return f"Camera(batch={len(self)}, width={self.width}, height={self.height}, dtype={self.dtype})"


def _check_points(points: torch.Tensor, batch: int, dim: int, name: str) -> None:
    if not isinstance(points, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(points).__name__}")
    if points.ndim != 3 or points.shape[-1] != dim or points.shape[0] != batch:
        raise ValueError(f"{name} must have shape ({batch}, N, {dim}), got {tuple(points.shape)}")
