"""The rigid placement DeformNet predicts its deformation from.

Global average pooling makes an image encoder blind to where the cloth is, and the grasps move the
cloth by about a third of its size, so the placement is not learned from pooled features: the
network predicts the deformation relative to the flat template placed at the observed footprint
(the ``template`` baseline: mask centroid and principal axes, cheap to compute), in that
placement's frame:
``verts = placed + R_placed @ displacement``.
"""

from __future__ import annotations

import numpy as np
import torch

from sft.observation import Observation
from sft.template import Template

__all__ = ["placement", "half_turn_placements"]


def _kabsch(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation R minimising ||R (a - mean a) - (b - mean b)||."""
    h = (a - a.mean(0)).T @ (b - b.mean(0))
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    return vt.T @ np.diag([1.0, 1.0, d]) @ u.T


def placement(obs: Observation, template: Template) -> tuple[torch.Tensor, torch.Tensor]:
    """(V, 3) placed flat template and its (3, 3) rotation from the rest pose."""
    from sft.classical.rigid import estimate_template

    placed = estimate_template(obs, template).vertices.double().numpy()
    rot = _kabsch(template.verts.double().numpy(), placed)
    return torch.from_numpy(placed).float(), torch.from_numpy(rot).float()


def half_turn_placements(obs: Observation, template: Template) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Both face-up placements at the observed footprint, a half turn apart (what :func:`placement`
    chooses between by colour): ``[(placed (V, 3), rotation (3, 3))]``."""
    from sft.classical.rigid import flat_placements

    rest = template.verts.double().numpy()
    return [(placed.float(), torch.from_numpy(_kabsch(rest, placed.double().numpy())).float())
            for placed in flat_placements(obs, template)[:2]]
