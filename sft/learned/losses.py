"""DeformNet's training losses (report eqs. 1-7).

- displacement (eq. 1): ``mean_i ||p'_i - p_i||^2``;
- face normals (eq. 2): ``mean_f (1 - n_f . n'_f)^2``;
- curvature (eq. 5): ``mean_i (RQmin'_i - RQmin_i)^2 + (RQmax'_i - RQmax_i)^2`` with the Rayleigh
  quotients of :func:`sft.geometry.rq_curvature`;
- isometry (eq. 6): ``mean_f ||G'_f - G^template_f||_F / ||G^template_f||_F``, the per-face metric
  tensor of the UV -> 3D map against the template's, relative (unit-free).

The report's weights (1, 0.3, 1000, 100) are the ``paper`` preset.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from sft.geometry import face_normals, metric_tensor, rq_curvature
from sft.settings import Settings

__all__ = ["DeformLossWeights", "PAPER_DEFORM_WEIGHTS", "DEFAULT_DEFORM_WEIGHTS", "DISPLACEMENT_ONLY", "ISOMETRY_1", "deformnet_losses"]


@dataclass(frozen=True)
class DeformLossWeights(Settings):
    """The weights of DeformNet's loss terms (report eq. 1-4)."""

    displacement: float = 1.0
    normal: float = 0.3
    curvature: float = 1000.0
    isometry: float = 100.0


PAPER_DEFORM_WEIGHTS = DeformLossWeights()
# The report's displacement, normal and curvature weights without the isometry term, which pulls the
# prediction towards the rest shape (at the report's weight it holds it there). Kept as an option.
DEFAULT_DEFORM_WEIGHTS = DeformLossWeights(1.0, 0.3, 1000.0, 0.0)
ISOMETRY_1 = DeformLossWeights(1.0, 0.3, 1000.0, 1.0)
DISPLACEMENT_ONLY = DeformLossWeights(1.0, 0.0, 0.0, 0.0)


def deformnet_losses(
    pred: torch.Tensor,
    truth: torch.Tensor,
    faces: torch.Tensor,
    uvs: torch.Tensor,
    rest: torch.Tensor,
    weights: DeformLossWeights = PAPER_DEFORM_WEIGHTS,
) -> dict[str, torch.Tensor]:
    """Each term and their weighted ``total``.

    Args:
        pred, truth: (B, V, 3) predicted and true vertices.
        faces: (F, 3). uvs: (V, 2). rest: (V, 3) the template's rest vertices.
    """
    if pred.shape != truth.shape or pred.ndim != 3 or pred.shape[-1] != 3:
        raise ValueError(f"pred and truth must both be (B, V, 3), got {tuple(pred.shape)} and {tuple(truth.shape)}")
    out = {"displacement": (pred - truth).pow(2).sum(-1).mean()}
    zero = pred.new_zeros(())
    if weights.normal:
        cos = (face_normals(pred, faces) * face_normals(truth, faces)).sum(-1)
        out["normal"] = (1.0 - cos).pow(2).mean()
    else:
        out["normal"] = zero
    if weights.curvature:
        a, b = rq_curvature(pred, faces), rq_curvature(truth, faces)
        out["curvature"] = ((a.rq_min - b.rq_min).pow(2) + (a.rq_max - b.rq_max).pow(2)).mean()
    else:
        out["curvature"] = zero
    if weights.isometry:
        g = metric_tensor(pred, faces, uvs)
        g0 = metric_tensor(rest[None].to(pred), faces, uvs)
        # Relative to the template's metric, so the term does not depend on the UV or length units
        # (an absolute ||G' - G|| grows with the template's metric and would swamp the other terms).
        out["isometry"] = ((g - g0).flatten(-2).norm(dim=-1) / g0.flatten(-2).norm(dim=-1)).mean()
    else:
        out["isometry"] = zero
    out["total"] = (weights.displacement * out["displacement"] + weights.normal * out["normal"]
                    + weights.curvature * out["curvature"] + weights.isometry * out["isometry"])
    return out
