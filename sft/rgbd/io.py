"""Colour, depth and intrinsics files as RGB-D cameras write them.

A RealSense, Kinect or ZED gives an 8-bit colour image, a 16-bit depth image in millimetres (0 where
the sensor saw nothing) and the intrinsics, often of two different sensors: the depth image may have
another size than the colour image and sit behind another lens. :func:`read_rgbd` reads the three
files, registers depth to colour when the depth camera's intrinsics and the depth-to-colour extrinsics
are given, and refuses depth whose range is implausible for such a camera (metres declared as
millimetres, or the reverse).
"""

from __future__ import annotations

import json
import os
import tokenize
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from sft.camera import Camera
from sft.errors import InputError
from sft.io import read_json

__all__ = ["RGBD", "read_rgbd", "read_extrinsics", "register_depth", "rotate_depth", "camera_points", "check_depth_range", "PLAUSIBLE_DEPTH_M",
           "camera_files", "pose_free_camera_file"]

# What an RGB-D camera at a table can see, in metres: closer than 5 cm or farther than 20 m means the
# depth unit is wrong, not the scene.
PLAUSIBLE_DEPTH_M = (0.05, 20.0)


@dataclass(frozen=True)
class RGBD:
    """One colour + depth frame, depth registered to the colour image (or a depth-only frame).

    Attributes:
        rgb: (H, W, 3) uint8, or None for a depth-only frame (no colour image).
        depth: (H, W) float32 z-depth in metres, 0 where invalid.
        camera: the colour camera (intrinsics; the identity as extrinsics: the pose is unknown);
            the depth camera of a depth-only frame.
        depth_scale: what the depth file's values were divided by.
    """

    rgb: np.ndarray | None
    depth: np.ndarray
    camera: Camera
    depth_scale: float = 1000.0

    def __post_init__(self) -> None:
        h, w = self.camera.height, self.camera.width
        if self.rgb is not None and (not isinstance(self.rgb, np.ndarray) or self.rgb.shape != (h, w, 3)
                                     or self.rgb.dtype != np.uint8):
            raise InputError(f"rgb must be a ({h}, {w}, 3) uint8 image or None (depth only), got "
                             f"{getattr(self.rgb, 'shape', type(self.rgb).__name__)} {getattr(self.rgb, 'dtype', '')}")
        if self.depth.shape != (h, w):
            raise InputError(f"depth must have shape ({h}, {w}) to match the colour camera, got {self.depth.shape}")

    @property
    def has_rgb(self) -> bool:
        """False for a depth-only frame."""
        return self.rgb is not None


def _read(path: Path, flags: int) -> np.ndarray:
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    data = np.fromfile(path, dtype=np.uint8)
    image = cv2.imdecode(data, flags) if data.size else None
    if image is None:
        raise InputError(f"{path}: cannot decode the image (corrupt, truncated or not an image)")
    return image


def read_extrinsics(path: str | os.PathLike) -> np.ndarray:
    """A 4 x 4 rigid transform from JSON: ``{"depth_to_color": [[...]]}``, ``{"matrix": ...}`` or the
    bare nested list; ``rotation`` (3 x 3) + ``translation`` (3) as RealSense reports them also work."""
    path = Path(path)
    data = read_json(path, "extrinsics file")
    try:
        if isinstance(data, dict) and "rotation" in data:
            m = np.eye(4)
            m[:3, :3] = np.asarray(data["rotation"], dtype=np.float64).reshape(3, 3)
            m[:3, 3] = np.asarray(data["translation"], dtype=np.float64).reshape(3)
        else:
            if isinstance(data, dict):
                data = data.get("depth_to_color", data.get("matrix"))
            m = np.asarray(data, dtype=np.float64)
    except (TypeError, ValueError, KeyError, OverflowError) as exc:
        raise InputError(f"{path}: expected a 4 x 4 matrix or rotation + translation ({exc})") from None
    if m.shape != (4, 4) or not np.isfinite(m).all():
        raise InputError(f"{path}: expected a finite 4 x 4 matrix, got shape {m.shape}")
    r = m[:3, :3]
    if np.abs(r @ r.T - np.eye(3)).max() > 1e-3 or np.linalg.det(r) < 0:
        raise InputError(f"{path}: the 3 x 3 block is not a rotation")
    return m


def check_depth_range(depth_m: np.ndarray, depth_scale: float, *, source: str = "depth",
                      plausible: tuple[float, float] = PLAUSIBLE_DEPTH_M) -> None:
    """Raise :class:`InputError` when no pixel is valid or the median valid depth is outside
    ``plausible`` metres, naming the likely unit mistake."""
    valid = depth_m[depth_m > 0]
    if valid.size == 0:
        raise InputError(f"{source}: no valid depth (every pixel is 0 or invalid)")
    median = float(np.median(valid))
    lo, hi = plausible
    if median < lo:
        raise InputError(
            f"{source}: median depth {median:.4g} m (file values / depth_scale {depth_scale:g}) is closer than "
            f"{lo} m: if the file holds metres rather than millimetres, pass --depth-scale 1"
        )
    if median > hi:
        raise InputError(
            f"{source}: median depth {median:.4g} m (file values / depth_scale {depth_scale:g}) is farther than "
            f"{hi} m: if the file holds millimetres, pass --depth-scale 1000"
        )


def camera_points(depth: np.ndarray, camera: Camera) -> np.ndarray:
    """(H, W, 3) float64 camera-frame point of every pixel of a (H, W) z-depth image (0 where invalid)."""
    return camera.depth_to_points(torch.from_numpy(depth.astype(np.float64))[None, None], frame="camera")[0].numpy()


def register_depth(depth: np.ndarray, depth_camera: Camera, color_camera: Camera, depth_to_color: np.ndarray) -> np.ndarray:
    """Depth (H_d, W_d) seen by ``depth_camera`` -> z-depth in the colour camera's image (H_c, W_c).

    Each valid depth pixel is back-projected, moved by ``depth_to_color`` (4 x 4, metres) and
    projected into the colour image; where several land on one pixel the nearest wins (a z-buffer).
    Colour pixels that no depth pixel reaches stay 0 (holes, filled later by cleaning if small).
    """
    kc = color_camera.intrinsics[0].double().numpy()
    pts = camera_points(depth, depth_camera)[depth > 0]
    pts = pts @ depth_to_color[:3, :3].T + depth_to_color[:3, 3]
    front = pts[:, 2] > 1e-6
    pts = pts[front]
    uc = np.round(kc[0, 0] * pts[:, 0] / pts[:, 2] + kc[0, 2]).astype(np.int64)
    vc = np.round(kc[1, 1] * pts[:, 1] / pts[:, 2] + kc[1, 2]).astype(np.int64)
    h, w = color_camera.height, color_camera.width
    inside = (uc >= 0) & (uc < w) & (vc >= 0) & (vc < h)
    out = np.full(h * w, np.inf)
    np.minimum.at(out, vc[inside] * w + uc[inside], pts[inside, 2])
    out[~np.isfinite(out)] = 0.0
    return out.reshape(h, w).astype(np.float32)


def rotate_depth(depth: np.ndarray, camera: Camera, rotation: np.ndarray, *, edge: float = 0.01) -> np.ndarray:
    """Z-depth (H, W) that ``camera`` would see turned about its centre by ``rotation`` (3 x 3:
    camera-frame points ``X -> R X``), resampled from ``depth`` (H, W, metres, 0 = invalid).

    A rotation about the centre maps pixels by the homography ``K R K^-1`` whatever the depth, so
    each new pixel's depth is interpolated (bilinearly, OpenCV's ``warpPerspective``) at the exact
    point it came from, and scaled by ``(R X)_z / X_z``, a function of that point's ray alone.
    :func:`register_depth`, which handles any transform, rounds every point to its nearest pixel
    instead: on a tilted surface that costs up to half a pixel's worth of the depth's slope.
    Interpolating across a depth edge (a fold's rim over the table) would invent depths between the
    two surfaces: pixels that sample within a pixel of such an edge (where the depth's 4-neighbour
    Laplacian exceeds ``edge`` of the depth) take the nearest pixel's value instead.
    Pixels whose interpolation would mix in invalid depth (or fall outside the image) are 0.
    """
    h, w = depth.shape
    k = camera.intrinsics[0].double().numpy()
    rot = np.asarray(rotation, dtype=np.float64)
    homography = k @ rot @ np.linalg.inv(k)  # source pixel -> new pixel
    valid = (depth > 0).astype(np.float32)
    moved = (camera_points(depth, camera) @ rot[2]).astype(np.float32)  # (R X)_z at each source pixel, 0 where invalid
    # A rim bends the depth where a surface, even a steep one, is nearly linear: the 4-neighbour
    # Laplacian's magnitude against ``edge`` of the depth, spread to the pixels next to it.
    bend = np.abs(cv2.Laplacian(moved, cv2.CV_32F, ksize=1, borderType=cv2.BORDER_REPLICATE))
    rim = cv2.dilate(((valid > 0) & (bend > edge * moved)).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0

    def warp(image: np.ndarray, flags: int) -> np.ndarray:
        return cv2.warpPerspective(image, homography, (w, h), flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)

    z, weight = warp(moved, cv2.INTER_LINEAR), warp(valid, cv2.INTER_LINEAR)
    smooth = np.where(weight > 1.0 - 1e-4, z / np.maximum(weight, 1e-6), 0.0)
    near_rim = warp(rim.astype(np.float32), cv2.INTER_LINEAR) > 0
    return np.where(near_rim, warp(moved, cv2.INTER_NEAREST), smooth).astype(np.float32)


def read_rgbd(
    rgb: str | os.PathLike | None,
    depth: str | os.PathLike,
    intrinsics: str | os.PathLike,
    *,
    depth_scale: float = 1000.0,
    depth_intrinsics: str | os.PathLike | None = None,
    depth_to_color: str | os.PathLike | None = None,
    plausible: tuple[float, float] = PLAUSIBLE_DEPTH_M,
) -> RGBD:
    """Read a colour image, a 16-bit (or float ``.npy``) depth image and the colour intrinsics.

    Args:
        rgb: 8-bit colour image (PNG, JPEG, ...), or None for a depth-only frame (``intrinsics`` are
            then those of the depth image, or of the camera it is registered to).
        depth: 16-bit PNG with value = metres x ``depth_scale`` (0 = invalid), or float32 ``.npy`` in
            metres (``depth_scale`` then ignored).
        intrinsics: the colour camera, our ``camera.json`` or Open3D's ``PinholeCameraIntrinsic`` JSON.
        depth_intrinsics, depth_to_color: the depth camera and the 4 x 4 depth-to-colour transform
            (metres); when given, depth is registered to colour (:func:`register_depth`). Without
            them the depth image must already be aligned: the same size as colour.
        plausible: median valid depth range in metres (see :func:`check_depth_range`).

    Raises:
        InputError: unreadable or corrupt files, sizes that do not match, principal point outside
            the image, no valid depth, implausible depth units.
    """
    if not depth_scale > 0:
        raise InputError(f"depth_scale must be positive, got {depth_scale}")
    depth_path = Path(depth)
    camera = _load_camera(Path(intrinsics))
    colour = None
    if rgb is not None:
        rgb_path = Path(rgb)
        colour = _read(rgb_path, cv2.IMREAD_COLOR)
        colour = cv2.cvtColor(colour, cv2.COLOR_BGR2RGB)
        if colour.shape[:2] != (camera.height, camera.width):
            raise InputError(f"{rgb_path}: image is {colour.shape[1]} x {colour.shape[0]} but {intrinsics} says "
                             f"{camera.width} x {camera.height}")
    if depth_path.suffix.lower() == ".npy":
        if not depth_path.is_file():
            raise InputError(f"{depth_path}: no such file")
        try:
            d = np.load(depth_path, allow_pickle=False)
        except (ValueError, OSError, EOFError, OverflowError, MemoryError, tokenize.TokenError) as exc:
            raise InputError(f"{depth_path}: cannot read ({exc})") from None
        if d.ndim != 2 or not np.issubdtype(d.dtype, np.floating):
            raise InputError(f"{depth_path}: expected a 2-D float array in metres, got {d.dtype} {d.shape}")
        with np.errstate(over="ignore"):  # values beyond float32 become inf: invalid, as NaN and inf are
            d = d.astype(np.float32)
        d = np.where(np.isfinite(d) & (d > 0), d, 0.0).astype(np.float32)
        scale = 1.0
    else:
        raw = _read(depth_path, cv2.IMREAD_UNCHANGED)
        if raw.ndim == 3:
            raise InputError(f"{depth_path}: expected a single-channel depth image, got {raw.shape[2]} channels")
        if raw.dtype != np.uint16:
            raise InputError(f"{depth_path}: expected a 16-bit depth image (value = metres x depth_scale), got {raw.dtype}")
        d = raw.astype(np.float32) / float(depth_scale)
        scale = float(depth_scale)
    check_depth_range(d, scale, source=str(depth_path), plausible=plausible)
    if depth_intrinsics is not None or depth_to_color is not None:
        if depth_intrinsics is None or depth_to_color is None:
            raise InputError("registering depth to colour needs both the depth intrinsics and the depth-to-colour extrinsics")
        dcam = _load_camera(Path(depth_intrinsics))
        if d.shape != (dcam.height, dcam.width):
            raise InputError(f"{depth_path}: image is {d.shape[1]} x {d.shape[0]} but {depth_intrinsics} says "
                             f"{dcam.width} x {dcam.height}")
        d = register_depth(d, dcam, camera, read_extrinsics(depth_to_color))
        check_depth_range(d, scale, source=f"{depth_path} registered to colour", plausible=plausible)
    elif colour is None:
        if d.shape != (camera.height, camera.width):
            raise InputError(f"{depth_path}: image is {d.shape[1]} x {d.shape[0]} but {intrinsics} says "
                             f"{camera.width} x {camera.height}")
    elif d.shape != colour.shape[:2]:
        raise InputError(
            f"{depth_path}: depth is {d.shape[1]} x {d.shape[0]} but colour is {colour.shape[1]} x {colour.shape[0]}; "
            "give the depth camera's intrinsics and the depth-to-colour extrinsics to register them"
        )
    return RGBD(rgb=None if colour is None else np.ascontiguousarray(colour), depth=d, camera=camera, depth_scale=scale)


def _load_camera(path: Path) -> Camera:
    camera = Camera.load(path)
    k = camera.intrinsics[0]
    cx, cy = float(k[0, 2]), float(k[1, 2])
    if not (0.0 <= cx <= camera.width - 1 and 0.0 <= cy <= camera.height - 1):
        raise InputError(f"{path}: principal point ({cx:g}, {cy:g}) lies outside the {camera.width} x {camera.height} "
                         "image: wrong intrinsics (or width/height swapped)")
    # A real camera's pose relative to the table is unknown: drop any extrinsics.
    return Camera(camera.intrinsics, None, width=camera.width, height=camera.height)


def to_tensors(frame: RGBD) -> tuple[torch.Tensor | None, torch.Tensor]:
    """(3, H, W) float RGB in [0, 1] (None for a depth-only frame) and (1, H, W) float depth of a frame."""
    if frame.rgb is None:
        return None, torch.from_numpy(frame.depth)[None]
    rgb = torch.from_numpy(frame.rgb).permute(2, 0, 1).float() / 255.0
    return rgb, torch.from_numpy(frame.depth)[None]


def pose_free_camera_file(folder: str | os.PathLike) -> Path | None:
    """A camera's intrinsics file in ``folder`` when it holds no camera pose: a ``camera.json``
    without ``world_to_camera``, else an Open3D ``intrinsics.json``; None when ``camera.json``
    has a pose (an observation folder), cannot be parsed (:meth:`sft.Observation.load` reports
    it), or neither file is there."""
    folder = Path(folder)
    cam = folder / "camera.json"
    if cam.is_file():
        try:
            return None if "world_to_camera" in json.loads(cam.read_text()) else cam
        except (json.JSONDecodeError, UnicodeDecodeError):
            return None
    return folder / "intrinsics.json" if (folder / "intrinsics.json").is_file() else None


def camera_files(folder: str | os.PathLike) -> tuple[Path | None, Path, Path] | None:
    """``(rgb, depth, intrinsics)`` when ``folder`` holds a camera's files rather than an
    observation (:func:`pose_free_camera_file`); ``rgb`` is None when the folder has no
    ``rgb.png`` (a depth-only frame), ``depth`` is ``depth.png`` or else ``depth.npy``. None for
    an observation folder (or anything else)."""
    folder = Path(folder)
    cam = pose_free_camera_file(folder)
    if cam is None:
        return None
    depth = folder / "depth.png" if (folder / "depth.png").is_file() else folder / "depth.npy"
    return folder / "rgb.png" if (folder / "rgb.png").exists() else None, depth, cam
