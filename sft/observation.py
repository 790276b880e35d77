"""One RGB-D view of the cloth: images plus the camera, and the observation folder format.

Folder layout (see ``docs/formats.md``)::

    rgb.png       optional, 8-bit RGB (without it the observation is depth-only: ``has_rgb`` False)
    depth.png     16-bit, value = z-depth x depth_scale, 0 = invalid    (or depth.npy, float32 z-depth)
    normals.png   optional, 8-bit, (n + 1) / 2 x 255, camera frame
    mask.png      optional, 8-bit, 255 = cloth
    camera.json   width, height, fx, fy, cx, cy, depth_scale, world_to_camera
"""

from __future__ import annotations

import json
import math
import os
import tokenize
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import torch

from sft.camera import Camera
from sft.errors import InputError
from sft.io import atomic_save_npy, atomic_write_image

__all__ = ["Observation", "fill_depth_holes", "normals_from_depth", "DEFAULT_DEPTH_SCALE"]

DEFAULT_DEPTH_SCALE = 1000.0  # depth.png counts 1/1000 of a unit: millimetres for a metric template


@dataclass(frozen=True, eq=False)
class Observation:
    """A single view, channels first and unbatched.

    Attributes:
        rgb: (3, H, W) float32 in [0, 1].
        depth: (1, H, W) float32 z-depth, 0 where invalid.
        normals: (3, H, W) float32 unit camera-frame normals facing the camera, 0 where unknown.
        mask: (1, H, W) bool, True on the cloth.
        camera: a :class:`~sft.Camera` of batch 1 and image size W x H.
        depth_scale: scale of ``depth.png`` (value = depth x depth_scale).
        has_rgb: False for a depth-only view (no colour image): ``rgb`` is then all zeros, kept so
            that every shape stays the same, and the methods run without their colour terms
            (no texture matches, no colour or optical-flow terms in the refinement).
    """

    rgb: torch.Tensor
    depth: torch.Tensor
    normals: torch.Tensor
    mask: torch.Tensor
    camera: Camera
    depth_scale: float = DEFAULT_DEPTH_SCALE
    has_rgb: bool = True

    def __post_init__(self) -> None:
        h, w = self.camera.height, self.camera.width
        if len(self.camera) != 1:
            raise InputError(f"an observation has one camera, got a batch of {len(self.camera)}")
        for name, value, channels in (("rgb", self.rgb, 3), ("depth", self.depth, 1), ("normals", self.normals, 3), ("mask", self.mask, 1)):
            if not isinstance(value, torch.Tensor):
                raise TypeError(f"{name} must be a torch.Tensor, got {type(value).__name__}")
            if value.shape != (channels, h, w):
                raise InputError(f"{name} must have shape ({channels}, {h}, {w}) to match the camera, got {tuple(value.shape)}")
        if self.mask.dtype != torch.bool:
            raise TypeError(f"mask must be bool, got {self.mask.dtype}")
        if not torch.isfinite(self.depth).all():
            raise InputError("depth must be finite (use 0 for invalid pixels)")
        if (self.depth < 0).any():
            raise InputError("depth must be >= 0 (0 marks invalid pixels)")
        if not self.depth_scale > 0:
            raise InputError(f"depth_scale must be positive, got {self.depth_scale}")
        if not isinstance(self.has_rgb, bool):
            raise TypeError(f"has_rgb must be a bool, got {type(self.has_rgb).__name__}")
        if not self.has_rgb and bool((self.rgb != 0).any()):
            raise InputError("has_rgb is False but rgb holds colour: a depth-only observation keeps rgb as zeros "
                             "(use Observation.without_rgb())")

    @property
    def height(self) -> int:
        return self.camera.height

    @property
    def width(self) -> int:
        return self.camera.width

    @property
    def valid(self) -> torch.Tensor:
        """(1, H, W) bool: pixels with valid depth."""
        return self.depth > 0

    @classmethod
    def from_images(
        cls,
        rgb: torch.Tensor | None,
        depth: torch.Tensor,
        camera: Camera,
        *,
        normals: torch.Tensor | None = None,
        mask: torch.Tensor | None = None,
        depth_scale: float = DEFAULT_DEPTH_SCALE,
    ) -> Observation:
        """Build an observation, computing missing normals (from depth) and a missing mask (valid
        depth). ``rgb`` (3, H, W) or None: a depth-only observation (``has_rgb`` False)."""
        if not isinstance(depth, torch.Tensor):
            raise TypeError(f"depth must be a torch.Tensor, got {type(depth).__name__}")
        if mask is None:
            mask = depth > 0
        if normals is None:
            normals = normals_from_depth(depth[None], camera)[0]
        has_rgb = rgb is not None
        if rgb is None:
            rgb = depth.new_zeros((3, *depth.shape[-2:]), dtype=torch.float32)
        return cls(rgb=rgb, depth=depth, normals=normals, mask=mask, camera=camera, depth_scale=depth_scale,
                   has_rgb=has_rgb)

    def without_rgb(self) -> Observation:
        """The same view, depth-only: ``rgb`` zeroed and ``has_rgb`` False."""
        return replace(self, rgb=torch.zeros_like(self.rgb), has_rgb=False)

    def to(self, device: torch.device | str) -> Observation:
        return replace(
            self,
            rgb=self.rgb.to(device),
            depth=self.depth.to(device),
            normals=self.normals.to(device),
            mask=self.mask.to(device),
            camera=self.camera.to(device),
        )

    # ----------------------------------------------------------------- I/O
    @classmethod
    def load(cls, folder: str | os.PathLike) -> Observation:
        """Read an observation folder; each problem raises :class:`~sft.errors.InputError` naming the file.

        A folder without ``rgb.png`` is depth-only (``has_rgb`` False); its depth must then hold a
        valid pixel (inside ``mask.png`` when there is one), since depth is all there is to fit.
        """
        folder = Path(folder)
        if not folder.is_dir():
            raise InputError(f"{folder}: no such observation folder")
        cam_path = folder / "camera.json"
        camera = Camera.load(cam_path)
        meta = json.loads(cam_path.read_text())
        try:
            depth_scale = float(meta.get("depth_scale", DEFAULT_DEPTH_SCALE))
        except (TypeError, ValueError, OverflowError):
            raise InputError(f"{cam_path}: depth_scale must be a number, got {meta.get('depth_scale')!r}") from None
        if not (depth_scale > 0 and math.isfinite(depth_scale)):
            raise InputError(f"{cam_path}: depth_scale must be positive and finite, got {depth_scale}")
        size = (camera.height, camera.width)

        rgb = None
        if (folder / "rgb.png").exists():
            rgb = _read_image(folder / "rgb.png", channels=3)
            _check_size(folder / "rgb.png", rgb, size)
        if (folder / "depth.png").is_file():
            path = folder / "depth.png"
            raw = _read_image(path, channels=1, depth=np.uint16)
            with np.errstate(all="ignore"):  # a tiny depth_scale: inf, or NaN where raw is 0
                depth = raw.astype(np.float32) / depth_scale
            if not np.isfinite(depth).all():
                raise InputError(f"{path}: depth / depth_scale {depth_scale:g} overflows float32; depth_scale is too small")
        elif (folder / "depth.npy").is_file():
            path = folder / "depth.npy"
            try:
                depth = np.load(path, allow_pickle=False)
            except (ValueError, OSError, EOFError, OverflowError, MemoryError, tokenize.TokenError) as exc:
                raise InputError(f"{path}: cannot read ({exc})") from None
            if depth.ndim == 3 and depth.shape[-1] == 1:
                depth = depth[..., 0]
            if depth.ndim != 2 or not np.issubdtype(depth.dtype, np.floating):
                raise InputError(f"{path}: expected a 2-D float array, got {depth.dtype} {depth.shape}")
            with np.errstate(over="ignore"):
                depth = depth.astype(np.float32)
            if not np.isfinite(depth).all():
                raise InputError(f"{path}: depth holds NaN or inf (or values beyond float32); mark invalid pixels with 0")
            if (depth < 0).any():
                raise InputError(f"{path}: depth holds negative values; mark invalid pixels with 0")
        else:
            raise InputError(f"{folder}: no depth.png or depth.npy")
        _check_size(path, depth, size)

        normals = mask = None
        if (folder / "normals.png").is_file():
            n8 = _read_image(folder / "normals.png", channels=3)
            _check_size(folder / "normals.png", n8, size)
            n = n8.astype(np.float32) / 255.0 * 2.0 - 1.0
            norm = np.linalg.norm(n, axis=-1, keepdims=True)
            # 8-bit quantization leaves |n| slightly off 1; renormalize, and keep (128,128,128)-ish as unknown.
            normals = torch.from_numpy(np.where(norm > 0.5, n / np.maximum(norm, 1e-6), 0.0)).permute(2, 0, 1).float()
        if (folder / "mask.png").is_file():
            m8 = _read_image(folder / "mask.png", channels=1)
            _check_size(folder / "mask.png", m8, size)
            mask = torch.from_numpy(m8 > 127)[None]
            # Neither says where the cloth is: an empty mask has no cloth, a full one no background.
            if not mask.any():
                raise InputError(f"{folder / 'mask.png'}: the mask is empty (no pixel above 127 marks the cloth)")
            if mask.all():
                raise InputError(f"{folder / 'mask.png'}: the mask covers the whole image; mark only the cloth "
                                 "(or leave mask.png out to find the cloth from depth)")

        if rgb is None:  # depth-only: the depth is all there is to fit
            if not (depth > 0).any():
                raise InputError(f"{path}: depth-only observation (no rgb.png) but the depth has no valid pixel "
                                 "(every value is 0); give a depth image with the cloth in it, or rgb.png")
            if mask is not None and not (torch.from_numpy(depth > 0) & mask[0]).any():
                raise InputError(f"{path}: depth-only observation (no rgb.png) but no pixel inside mask.png has "
                                 "valid depth; give depth where the cloth is, or rgb.png")
        rgb_t = None if rgb is None else torch.from_numpy(rgb).permute(2, 0, 1).float() / 255.0
        depth_t = torch.from_numpy(depth)[None]
        return cls.from_images(rgb_t, depth_t, camera, normals=normals, mask=mask, depth_scale=depth_scale)

    def save(self, folder: str | os.PathLike, *, depth_format: str = "png") -> Path:
        """Write the folder format; ``depth_format`` is {'png', 'npy'}. Each file is written atomically.
        A depth-only observation writes no ``rgb.png`` (and removes one left from before)."""
        if depth_format not in ("png", "npy"):
            raise InputError(f"depth_format must be 'png' or 'npy', got {depth_format!r}")
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        from sft.texture import rgb_to_uint8

        if self.has_rgb:
            atomic_write_image(folder / "rgb.png", rgb_to_uint8(self.rgb))
        elif (folder / "rgb.png").exists():  # a stale colour image would make the folder an RGB-D one
            (folder / "rgb.png").unlink()
        depth = self.depth.detach().cpu()[0].double().numpy()
        if depth_format == "png":
            scaled = np.round(depth * self.depth_scale)
            if scaled.max() > np.iinfo(np.uint16).max:
                raise InputError(
                    f"depth {depth.max():.4g} x depth_scale {self.depth_scale:g} overflows 16 bits; "
                    "lower depth_scale or save depth as npy"
                )
            atomic_write_image(folder / "depth.png", scaled.astype(np.uint16))
            stale = folder / "depth.npy"
        else:
            atomic_save_npy(folder / "depth.npy", depth.astype(np.float32))
            stale = folder / "depth.png"
        if stale.exists():  # two depth files would make loading ambiguous
            stale.unlink()
        n = self.normals.detach().cpu().permute(1, 2, 0).numpy()
        n8 = np.where(np.abs(n).sum(-1, keepdims=True) > 0, np.round((n + 1.0) * 0.5 * 255.0), 128).astype(np.uint8)
        atomic_write_image(folder / "normals.png", n8)
        atomic_write_image(folder / "mask.png", self.mask.detach().cpu()[0].numpy().astype(np.uint8) * 255)
        self.camera.save(folder / "camera.json", extra={"depth_scale": self.depth_scale})
        return folder


def fill_depth_holes(obs: Observation) -> Observation:
    """``obs`` with the depth holes inside its mask filled from the cloth's own valid depth
    (OpenCV Navier-Stokes inpainting, nothing taken from outside the mask) and the normals computed
    from the filled depth there and wherever in the mask the holes had left them unknown (0);
    every other pixel as it was. A camera leaves holes where the
    training renders never do, so this is what the networks see; the fit's data terms still use
    the depth as measured.

    Returns ``obs`` itself when the mask has no hole in its depth (or none to fill from).
    """
    holes = (obs.mask & (obs.depth <= 0))[0]
    known = (obs.mask & (obs.depth > 0))[0]
    if not holes.any() or not known.any():
        return obs
    d = obs.depth[0].detach().cpu().numpy().astype(np.float32)
    # Every pixel without the cloth's depth is inpainted (so that the zeros outside the mask do not
    # bleed in); only the holes inside the mask are kept.
    unknown = (~known).cpu().numpy().astype(np.uint8)
    filled = cv2.inpaint(d, unknown, 3, cv2.INPAINT_NS)
    hole = holes.cpu().numpy()
    d = np.where(hole, filled, d).astype(np.float32)
    depth = torch.from_numpy(d).to(device=obs.depth.device, dtype=obs.depth.dtype)[None]
    new_normals = normals_from_depth(depth[None], obs.camera.to(depth.device))[0]
    normals = torch.where(holes[None] | ((obs.normals == 0).all(0, keepdim=True) & obs.mask), new_normals, obs.normals)
    return replace(obs, depth=depth, normals=normals)


def normals_from_depth(depth: torch.Tensor, camera: Camera, *, erode: int = 1) -> torch.Tensor:
    """Camera-frame unit normals from z-depth with kornia, turned to face the camera.

    Args:
        depth: (B, 1, H, W) z-depth, 0 where invalid.
        camera: B cameras (or one shared).
        erode: pixels whose (2 erode + 1)^2 neighbourhood has invalid depth get normal 0, since finite
            differences across a depth hole or the cloth's edge are meaningless.

    Returns:
        (B, 3, H, W) normals, 0 where unknown.
    """
    from kornia.geometry.depth import depth_to_normals
    from kornia.morphology import erosion

    if depth.ndim != 4 or depth.shape[1] != 1:
        raise ValueError(f"depth must have shape (B, 1, H, W), got {tuple(depth.shape)}")
    k = camera.intrinsics.to(device=depth.device, dtype=depth.dtype)
    if len(k) == 1 and len(depth) > 1:
        k = k.expand(len(depth), 3, 3)
    normals = depth_to_normals(depth, k)
    # Face the camera: the normal and the pixel's viewing ray must point in opposite directions.
    facing = torch.where((normals * _rays(depth, k)).sum(1, keepdim=True) > 0, -1.0, 1.0).to(depth.dtype)
    normals = normals * facing
    valid = (depth > 0).to(depth.dtype)
    if erode > 0:
        valid = erosion(valid, torch.ones(2 * erode + 1, 2 * erode + 1, dtype=depth.dtype, device=depth.device), border_type="constant", border_value=0.0)
    normals = torch.nan_to_num(normals) * valid
    return normals


def _rays(depth: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
    b, _, h, w = depth.shape
    ys, xs = torch.meshgrid(torch.arange(h, dtype=depth.dtype, device=depth.device), torch.arange(w, dtype=depth.dtype, device=depth.device), indexing="ij")
    x = (xs - k[:, None, None, 0, 2]) / k[:, None, None, 0, 0]
    y = (ys - k[:, None, None, 1, 2]) / k[:, None, None, 1, 1]
    return torch.stack([x, y, torch.ones_like(x)], 1)


def _read_image(path: Path, *, channels: int, depth=np.uint8) -> np.ndarray:
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    data = np.fromfile(path, dtype=np.uint8)
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if image is None:
        raise InputError(f"{path}: cannot decode the image (corrupt, truncated or not an image)")
    if image.dtype != depth:
        bits = {np.uint8: 8, np.uint16: 16}
        raise InputError(
            f"{path}: expected a {bits.get(depth, depth)}-bit image, got {image.dtype} "
            f"({'depth PNGs must be 16-bit: value = depth x depth_scale' if depth is np.uint16 else 'use 8 bits per channel'})"
        )
    if channels == 1:
        if image.ndim == 3:
            if image.shape[2] != 1 and not (image.shape[2] >= 3 and np.array_equal(image[..., 0], image[..., 1])):
                raise InputError(f"{path}: expected a single-channel image, got {image.shape[2]} channels")
            image = image[..., 0]
        return image
    if image.ndim != 3 or image.shape[2] not in (3, 4):
        raise InputError(f"{path}: expected an RGB image, got shape {image.shape}")
    return cv2.cvtColor(image[..., :3], cv2.COLOR_BGR2RGB)


def _check_size(path: Path, image: np.ndarray, size: tuple[int, int]) -> None:
    if image.shape[:2] != size:
        raise InputError(
            f"{path}: image is {image.shape[1]} x {image.shape[0]} but camera.json says {size[1]} x {size[0]}"
        )
