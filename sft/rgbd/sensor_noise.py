"""The simulated depth sensor's model: how it degrades the exact z-depth that :mod:`sft.rgbd.sensor` ray casts.

:func:`degrade_depth` takes the exact z-depth ``z`` (metres) through these effects, each drawn from
its own random stream:

1. flying pixels: a pixel whose 4-neighbour lies across a depth jump larger than
   ``10 z / f`` (a surface steeper than about 84 degrees to the ray; ``f`` the mean focal length in
   pixels) takes, with probability ``flying_pixels``, the depth ``z + u (z_n - z)``, ``u ~ U(0, 1)``,
   ``z_n`` the neighbour across the largest jump;
2. noise: ``z += N(0, (noise_at_1m z^2)^2)``, the quadratic growth of structured-light and stereo
   sensors (depth from disparity: ``dz = z^2 / (f b) d(disparity)``);
3. holes where ``|cos|`` of the angle between the surface normal and the viewing ray is below
   ``grazing_cos``, and beyond ``max_range``;
4. quantization: the stored value is ``round(z * depth_scale)`` (uint16, 0 = invalid);
5. blob-shaped dropouts when ``missing > 0``: a white-noise image blurred by a Gaussian of about 2 %
   of the image size, and the ``round(missing * n)`` valid pixels where it is lowest dropped, so the
   holes are blobs and cover that fraction of the ``n`` valid pixels.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, fields

import cv2
import numpy as np

__all__ = ["SensorModel", "degrade_depth", "flying_pixels", "drop_blobs"]

_EDGE_JUMP_PX = 10.0  # depth jump, in units of z / f, that makes a depth edge
_BLOB_SIGMA = 0.02  # of the larger image side


@dataclass(frozen=True)
class SensorModel:
    """How the simulated sensor degrades the exact images (see the module docstring for the model).

    Attributes:
        depth_scale: depth PNG value per metre (1000: millimetres), > 0.
        noise_at_1m: depth noise std in metres at 1 m, >= 0; the std grows as ``z^2``.
        grazing_cos: holes where ``|cos|`` of the normal-to-ray angle is below this, in [0, 1).
        flying_pixels: probability that a depth-edge pixel gets a mixed depth, in [0, 1].
        missing: extra fraction of the valid pixels dropped in blobs, in [0, 1).
        max_range: metres, > 0; farther pixels are 0. ``max_range * depth_scale`` must fit 16 bits.
        rgb_noise: colour noise std in 8-bit levels, >= 0.

    Raises:
        TypeError: a value that is not a real number. ValueError: one that is not finite or
            outside its range, or a ``max_range * depth_scale`` above 65535.
    """

    depth_scale: float = 1000.0
    noise_at_1m: float = 0.002
    grazing_cos: float = 0.15
    flying_pixels: float = 0.5
    missing: float = 0.0
    max_range: float = 4.0
    rgb_noise: float = 2.0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, numbers.Real):
                raise TypeError(f"SensorModel.{f.name} must be a real number, got {type(value).__name__}")
            if not math.isfinite(value):
                raise ValueError(f"SensorModel.{f.name} must be finite, got {value}")
        checks = (
            ("depth_scale", self.depth_scale > 0, "> 0"),
            ("noise_at_1m", self.noise_at_1m >= 0, ">= 0"),
            ("grazing_cos", 0 <= self.grazing_cos < 1, "in [0, 1)"),
            ("flying_pixels", 0 <= self.flying_pixels <= 1, "in [0, 1]"),
            ("missing", 0 <= self.missing < 1, "in [0, 1)"),
            ("max_range", self.max_range > 0, "> 0"),
            ("rgb_noise", self.rgb_noise >= 0, ">= 0"),
        )
        for name, ok, expected in checks:
            if not ok:
                raise ValueError(f"SensorModel.{name} must be {expected}, got {getattr(self, name)}")
        if self.max_range * self.depth_scale > 65535:
            raise ValueError(
                f"max_range * depth_scale must fit a 16-bit PNG (<= 65535), got "
                f"{self.max_range} m x {self.depth_scale} = {self.max_range * self.depth_scale:g}"
            )


def degrade_depth(z: np.ndarray, valid: np.ndarray, cos: np.ndarray, *, focal: float, sensor: SensorModel,
                  rng_flying: np.random.Generator, rng_noise: np.random.Generator,
                  rng_missing: np.random.Generator) -> np.ndarray:
    """The sensor's (H, W) uint16 depth (metres x ``sensor.depth_scale``, 0 = invalid) of the exact
    (H, W) z-depth ``z`` (metres; 0 where ``valid`` is False), effects 1-5 of the module docstring.

    Args:
        valid: (H, W) bool, the pixels whose ray hit a surface.
        cos: (H, W) ``|cos|`` of the angle between each hit's normal and its viewing ray.
        focal: the mean focal length in pixels.
        rng_flying, rng_noise, rng_missing: the streams of effects 1, 2 and 5.
    """
    if sensor.flying_pixels > 0:
        z = flying_pixels(z, valid, focal, sensor.flying_pixels, rng_flying)
    if sensor.noise_at_1m > 0:
        z = z + rng_noise.standard_normal(z.shape) * (sensor.noise_at_1m * z**2)
    valid = valid & (cos >= sensor.grazing_cos) & (z <= sensor.max_range) & (z > 0)
    depth = np.where(valid, np.round(z * sensor.depth_scale), 0.0)
    depth = np.clip(depth, 0, 65535).astype(np.uint16)
    if sensor.missing > 0:
        depth = drop_blobs(depth, sensor.missing, rng_missing)
    return depth


def flying_pixels(z: np.ndarray, valid: np.ndarray, focal: float, prob: float, rng: np.random.Generator) -> np.ndarray:
    """Effect 1: ``z`` (H, W) metres with depths mixed across depth edges, each edge pixel with
    probability ``prob``; ``valid`` (H, W) bool, ``focal`` in pixels. Draws two (H, W) uniform
    fields from ``rng`` (whether to mix, and by how much)."""
    h, w = z.shape
    best = np.zeros_like(z)  # signed jump to the neighbour across the largest edge
    pad_z = np.pad(z, 1)
    pad_v = np.pad(valid, 1)
    for dy, dx in ((-1, 0), (1, 0), (0, -1), (0, 1)):
        zn = pad_z[1 + dy : 1 + dy + h, 1 + dx : 1 + dx + w]
        vn = pad_v[1 + dy : 1 + dy + h, 1 + dx : 1 + dx + w]
        jump = np.where(valid & vn, zn - z, 0.0)
        edge = np.abs(jump) > _EDGE_JUMP_PX * z / focal
        best = np.where(edge & (np.abs(jump) > np.abs(best)), jump, best)
    edge = best != 0
    draw = rng.random(z.shape)
    mix = rng.random(z.shape)
    chosen = edge & (draw < prob)
    return np.where(chosen, z + mix * best, z)


def drop_blobs(depth: np.ndarray, fraction: float, rng: np.random.Generator) -> np.ndarray:
    """Effect 5: a copy of the (H, W) uint16 ``depth`` with ``round(fraction * n)`` of its n valid
    (non-zero) pixels set to 0, where a smooth random field (white noise blurred by a Gaussian of
    2 % of the larger side, reflected at the border) is lowest; ``depth`` itself when none is dropped."""
    valid = depth > 0
    n_drop = round(fraction * int(valid.sum()))
    if n_drop == 0:
        return depth
    sigma = max(1.0, _BLOB_SIGMA * max(depth.shape))
    field = cv2.GaussianBlur(rng.standard_normal(depth.shape).astype(np.float32), (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
    idx = np.flatnonzero(valid)
    drop = idx[np.argsort(field.ravel()[idx], kind="stable")[:n_drop]]
    out = depth.copy()
    out.reshape(-1)[drop] = 0
    return out
