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

__all__ = ["CameraSampling", "sample_camera"]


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
    """

    distance: float = 10.0
    elevation_deg: float = 55.0
    azimuth_deg: float = 0.0
    fov_deg: float = 50.0
    target_jitter: float = 0.15
    eye_jitter: float = 0.2
    angle_jitter_deg: float = 4.0
    roll_jitter_deg: float = 3.0

    def to_dict(self) -> dict:
        return asdict(self)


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
    scale = shorter_side / 4.0
    centre = 0.5 * (verts.min(0) + verts.max(0))
    target = np.array([centre[0], centre[1], 0.0]) + np.append(rng.normal(0.0, sampling.target_jitter * scale, 2), 0.0)
    elev = math.radians(sampling.elevation_deg + rng.normal(0.0, sampling.angle_jitter_deg))
    azim = math.radians(sampling.azimuth_deg + rng.normal(0.0, sampling.angle_jitter_deg))
    direction = np.array([math.sin(azim) * math.cos(elev), -math.cos(azim) * math.cos(elev), math.sin(elev)])
    eye = target + sampling.distance * scale * direction + rng.normal(0.0, sampling.eye_jitter * scale, 3)
    camera = Camera.look_at(eye=eye.tolist(), target=target.tolist(), width=width, height=height, fov_deg=sampling.fov_deg)
    roll = math.radians(rng.normal(0.0, sampling.roll_jitter_deg))
    # Roll about the optical axis: rotate the camera frame's x and y.
    c, s = math.cos(roll), math.sin(roll)
    rz = torch.tensor([[c, -s, 0.0, 0.0], [s, c, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
    return Camera(camera.intrinsics, rz @ camera.world_to_camera, width=width, height=height)
