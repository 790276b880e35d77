"""DeformNet's training losses (report eqs. 1-7).

- displacement (eq. 1): ``mean_i ||p'_i - p_i||^2``;
- face normals (eq. 2): ``mean_f (1 - n_f . n'_f)^2``;
- curvature (eq. 5): ``mean_i (RQmin'_i - RQmin_i)^2 + (RQmax'_i - RQmax_i)^2`` with the Rayleigh
  quotients of :func:`sft.geometry.rq_curvature`;
- isometry (eq. 6): ``mean_f ||G'_f - G^template_f||_F / ||G^template_f||_F``, the per-face metric
  tensor of the UV -> 3D map against the template's, relative (unit-free).

The report's weights (1, 0.3, 1000, 100) are the ``paper`` preset.

Symmetric targets: on a template that looks the same under vertex relabellings ``p_s`` (the rows of
:meth:`sft.template.Template.symmetries`, row 0 the identity), the images cannot tell ``truth`` from
``truth[p_s]``. :func:`symmetric_vertex_loss` is then the displacement against the nearest of them,
``mean_b min_s mean_i ||p'_bi - p_b,p_s(i)||^2``; the minimum is taken by its argmin (the first on
ties), so the gradient is that of the displacement against the chosen relabelling.
:func:`deformnet_losses` with ``symmetries`` uses the chosen relabelling for every term.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from sft.geometry import face_normals, metric_tensor, rq_curvature
from sft.settings import Settings
from sft.template import check_symmetries

__all__ = ["DeformLossWeights", "PAPER_DEFORM_WEIGHTS", "DEFAULT_DEFORM_WEIGHTS", "DISPLACEMENT_ONLY", "ISOMETRY_1", "deformnet_losses",
           "symmetric_truth", "symmetric_vertex_loss"]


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


def _check_pair(pred: torch.Tensor, truth: torch.Tensor) -> None:
    if pred.shape != truth.shape or pred.ndim != 3 or pred.shape[-1] != 3:
        raise ValueError(f"pred and truth must both be (B, V, 3), got {tuple(pred.shape)} and {tuple(truth.shape)}")


def symmetric_truth(pred: torch.Tensor, truth: torch.Tensor, symmetries: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Each sample's truth relabelled by the symmetry nearest the prediction.

    Args:
        pred, truth: (B, V, 3) predicted and true vertices.
        symmetries: (S, V) int64 vertex relabellings (:meth:`sft.template.Template.symmetries`).

    Returns:
        ``(target, index)``: (B, V, 3) ``truth[b, p_s*(b)]`` and (B,) int64 ``s*(b) = argmin_s
        mean_i ||pred_bi - truth_b,p_s(i)||^2`` (the first on ties). The choice is not
        differentiated; ``target`` is differentiable in ``truth``.
    """
    _check_pair(pred, truth)
    v = pred.shape[1]
    check_symmetries(symmetries, v)
    symmetries = symmetries.to(truth.device)
    with torch.no_grad():
        candidates = truth[:, symmetries]  # (B, S, V, 3)
        index = (pred.detach()[:, None] - candidates).pow(2).sum(-1).mean(-1).argmin(1)  # (B,)
    return truth[torch.arange(truth.shape[0], device=truth.device)[:, None], symmetries[index]], index


def symmetric_vertex_loss(pred: torch.Tensor, truth: torch.Tensor, symmetries: torch.Tensor) -> torch.Tensor:
    """The displacement loss up to the template's symmetries:
    ``mean_b min_s mean_i ||pred_bi - truth_b,p_s(i)||^2`` (a scalar).

    Args:
        pred, truth: (B, V, 3) predicted and true vertices.
        symmetries: (S, V) int64 vertex relabellings, row 0 the identity; a single identity row
            gives the displacement term of :func:`deformnet_losses`.
    """
    target, _ = symmetric_truth(pred, truth, symmetries)
    return (pred - target).pow(2).sum(-1).mean()


def deformnet_losses(
    pred: torch.Tensor,
    truth: torch.Tensor,
    faces: torch.Tensor,
    uvs: torch.Tensor,
    rest: torch.Tensor,
    weights: DeformLossWeights = PAPER_DEFORM_WEIGHTS,
    *,
    symmetries: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """Each term and their weighted ``total``.

    Args:
        pred, truth: (B, V, 3) predicted and true vertices.
        faces: (F, 3). uvs: (V, 2). rest: (V, 3) the template's rest vertices.
        symmetries: (S, V) int64 vertex relabellings (``template.symmetries()``): each sample's
            truth is first replaced by its relabelling nearest the prediction
            (:func:`symmetric_truth`), so the displacement is :func:`symmetric_vertex_loss` and the
            other terms compare against the same target. None (the default): the truth as given.
    """
    _check_pair(pred, truth)
    if symmetries is not None:
        truth, _ = symmetric_truth(pred, truth, symmetries)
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
