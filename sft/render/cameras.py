"""Per-sample scene randomisation: the camera that looks at the settled cloth.

The report's setting: a camera looking down obliquely at the table, with small random translation
and rotation offsets per sample. Lengths scale with the template's shorter side (the defaults are
for the 4-unit side), so a metric 0.4 m cloth gets the same framing as the 4-unit one.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
import torch

from sft.camera import Camera
from sft.errors import InputError

__all__ = ["CameraSampling", "CAMERA_SAMPLINGS", "sample_camera"]


@dataclass(frozen=True)
class CameraSampling:
    """How cameras are drawn (lengths for a 4-unit shorter side; scaled by ``shorter_side / 4``).

    Attributes:
        distance: eye-to-target distance.
        elevation_deg: angle of the viewing ray above the table plane (90 = straight down).
        azimuth_deg: direction the camera looks from, measured in the table plane from -y.
        fov_deg: horizontal field of view.
        target_jitter: std of the target's offset from the cloth's centre, per axis in the plane.
        eye_jitter: std of the eye's translation offset, per axis.
        angle_jitter_deg: std of the elevation and azimuth offsets.
        roll_jitter_deg: std of the roll about the viewing axis.
        elevation_range_deg, azimuth_range_deg, fov_range_deg: (min, max) to draw the elevation,
            azimuth and field of view from uniformly, in place of the fixed values above (None: the
            fixed value). With any range set the camera is framed by the cloth's extent, the image's
            up is the table direction away from the camera (well defined straight down too), and
            ``distance`` is unused.
        fill_range: (min, max) of the view's width at the target over the settled cloth's largest
            extent in the table plane (only with a range set; default (1.3, 1.9)).
    """

    distance: float = 10.0
    elevation_deg: float = 55.0
    azimuth_deg: float = 0.0
    fov_deg: float = 50.0
    target_jitter: float = 0.15
    eye_jitter: float = 0.2
    angle_jitter_deg: float = 4.0
    roll_jitter_deg: float = 3.0
    elevation_range_deg: tuple[float, float] | None = None
    azimuth_range_deg: tuple[float, float] | None = None
    fov_range_deg: tuple[float, float] | None = None
    fill_range: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        for name in ("elevation_range_deg", "azimuth_range_deg", "fov_range_deg", "fill_range"):
            value = getattr(self, name)
            if value is None:
                continue
            try:
                lo, hi = (float(x) for x in value)
            except (TypeError, ValueError):
                raise InputError(f"CameraSampling.{name} must be (min, max), got {value!r}") from None
            if not lo <= hi:
                raise InputError(f"CameraSampling.{name} must have min <= max, got {value!r}")
            object.__setattr__(self, name, (lo, hi))
        if self.fov_range_deg is not None and not (0 < self.fov_range_deg[0] and self.fov_range_deg[1] < 180):
            raise InputError(f"CameraSampling.fov_range_deg must lie in (0, 180), got {self.fov_range_deg!r}")
        if self.elevation_range_deg is not None and not (0 < self.elevation_range_deg[0] and self.elevation_range_deg[1] <= 90):
            raise InputError(f"CameraSampling.elevation_range_deg must lie in (0, 90], got {self.elevation_range_deg!r}")
        if self.fill_range is not None and not self.fill_range[0] > 0:
            raise InputError(f"CameraSampling.fill_range must be positive, got {self.fill_range!r}")

    @property
    def ranged(self) -> bool:
        """Whether any range is set (the framed sampling)."""
        return any(r is not None for r in (self.elevation_range_deg, self.azimuth_range_deg, self.fov_range_deg, self.fill_range))

    def to_dict(self) -> dict:
        """The settings as JSON types; unset ranges are left out (so older datasets' records still match)."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items() if v is not None}


#: Named camera samplings (``sft generate --cameras``): the report's oblique view; views from
#: straight down to the report's angle, from any side, with fields of view of 40-70 degrees; top-down.
CAMERA_SAMPLINGS = {
    "report": CameraSampling(),
    "varied": CameraSampling(elevation_range_deg=(55.0, 90.0), azimuth_range_deg=(0.0, 360.0), fov_range_deg=(40.0, 70.0)),
    "top-down": CameraSampling(elevation_range_deg=(86.0, 90.0), azimuth_range_deg=(0.0, 360.0), fov_range_deg=(45.0, 60.0),
                               angle_jitter_deg=1.0),
}


def sample_camera(
    rng: np.random.Generator,
    verts: np.ndarray,
    *,
    shorter_side: float,
    width: int = 128,
    height: int = 128,
    sampling: CameraSampling = CameraSampling(),
) -> Camera:
    """Draw a camera looking at the cloth ``verts`` (V, 3) with the offsets of ``sampling``."""
    if sampling.ranged:
        return _framed_camera(rng, verts, shorter_side=shorter_side, width=width, height=height, sampling=sampling)
    scale = shorter_side / 4.0
    centre = 0.5 * (verts.min(0) + verts.max(0))
    target = np.array([centre[0], centre[1], 0.0]) + np.append(rng.normal(0.0, sampling.target_jitter * scale, 2), 0.0)
    elev = math.radians(sampling.elevation_deg + rng.normal(0.0, sampling.angle_jitter_deg))
    azim = math.radians(sampling.azimuth_deg + rng.normal(0.0, sampling.angle_jitter_deg))
    direction = np.array([math.sin(azim) * math.cos(elev), -math.cos(azim) * math.cos(elev), math.sin(elev)])
    eye = target + sampling.distance * scale * direction + rng.normal(0.0, sampling.eye_jitter * scale, 3)
    camera = Camera.look_at(eye=eye.tolist(), target=target.tolist(), width=width, height=height, fov_deg=sampling.fov_deg)
    return _rolled(rng, camera, sampling)


def _framed_camera(rng: np.random.Generator, verts: np.ndarray, *, shorter_side: float, width: int, height: int,
                   sampling: CameraSampling) -> Camera:
    """The ranged sampling: angles and field of view drawn from their ranges, the distance set so that
    the view spans ``fill`` times the cloth's largest planar extent."""

    def draw(value: float, rng_range: tuple[float, float] | None) -> float:
        return float(rng.uniform(*rng_range)) if rng_range is not None else float(value)

    scale = shorter_side / 4.0
    elev_deg = min(90.0, draw(sampling.elevation_deg, sampling.elevation_range_deg) + rng.normal(0.0, sampling.angle_jitter_deg))
    azim = math.radians(draw(sampling.azimuth_deg, sampling.azimuth_range_deg) + rng.normal(0.0, sampling.angle_jitter_deg))
    fov = draw(sampling.fov_deg, sampling.fov_range_deg)
    fill = draw(0.0, sampling.fill_range or (1.3, 1.9))
    centre = 0.5 * (verts.min(0) + verts.max(0))
    extent = float(np.ptp(verts[:, :2], axis=0).max())
    target = np.array([centre[0], centre[1], 0.0]) + np.append(rng.normal(0.0, sampling.target_jitter * scale, 2), 0.0)
    # Half the view (narrower image side) covers half of fill x extent.
    half_fov = math.atan(math.tan(math.radians(fov) / 2.0) * min(width, height) / width)
    distance = 0.5 * fill * extent / math.tan(half_fov)
    elev = math.radians(elev_deg)
    horizontal = np.array([math.sin(azim), -math.cos(azim), 0.0])
    direction = math.cos(elev) * horizontal + np.array([0.0, 0.0, math.sin(elev)])
    eye = target + distance * direction + rng.normal(0.0, sampling.eye_jitter * scale, 3)
    up = (np.array([0.0, 0.0, 1.0]) - horizontal).tolist()  # away from the camera across the table
    camera = Camera.look_at(eye=eye.tolist(), target=target.tolist(), up=up, width=width, height=height, fov_deg=fov)
    return _rolled(rng, camera, sampling)


def _rolled(rng: np.random.Generator, camera: Camera, sampling: CameraSampling) -> Camera:
    """``camera`` rolled about its optical axis by an angle drawn with ``sampling.roll_jitter_deg``
    (the camera frame's x and y turned)."""
    roll = math.radians(rng.normal(0.0, sampling.roll_jitter_deg))
    c, s = math.cos(roll), math.sin(roll)
    rz = torch.tensor([[c, -s, 0.0, 0.0], [s, c, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
    return Camera(camera.intrinsics, rz @ camera.world_to_camera, width=camera.width, height=camera.height)
