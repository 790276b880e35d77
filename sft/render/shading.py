"""The shading model shared by the exact and the differentiable renderer.

Lambert with an ambient term and a directional light fixed in the camera frame, double-sided
(``|n . l|``), so that a cloth seen from its back is lit like its front:

    rgb = albedo * (ambient + (1 - ambient) * |n . l|)
"""

from __future__ import annotations

import torch

__all__ = ["DEFAULT_LIGHT", "DEFAULT_AMBIENT", "lambert"]

# Direction *towards* the light, camera frame: from the camera and a little above (image y is down).
DEFAULT_LIGHT = (0.0, -0.5, -1.0)
DEFAULT_AMBIENT = 0.3


def lambert(
    albedo: torch.Tensor,
    normals: torch.Tensor,
    *,
    light: tuple[float, float, float] | torch.Tensor = DEFAULT_LIGHT,
    ambient: float = DEFAULT_AMBIENT,
) -> torch.Tensor:
    """Shade albedo (..., 3) with unit camera-frame normals (..., 3); returns (..., 3)."""
    if albedo.shape != normals.shape or albedo.shape[-1] != 3:
        raise ValueError(f"albedo and normals must share a shape (..., 3), got {tuple(albedo.shape)} and {tuple(normals.shape)}")
    if not 0.0 <= ambient <= 1.0:
        raise ValueError(f"ambient must be in [0, 1], got {ambient}")
    l = torch.as_tensor(light, dtype=normals.dtype, device=normals.device)
    l = l / l.norm()
    cos = (normals * l).sum(-1, keepdim=True).abs()
    return albedo * (ambient + (1.0 - ambient) * cos)
