"""How well a fit explains its observation: a score computed from the final mesh alone.

The estimate is ray cast exactly (:func:`sft.render.raycast.raycast_hits`, the ray caster that made
the synthetic data) with the observation's camera, and compared with what was observed:

- ``silhouette_iou``: ``|M_r & M_o| / |M_r | M_o|`` of the rendered mask ``M_r`` and the observed
  mask ``M_o``; 1 when the estimate covers exactly the cloth's pixels.
- ``depth_residual_median``, ``depth_residual_mean``: ``|D_r - D_o|`` over the pixels inside the
  observed mask where both the render and the observation have depth, in the observation's units
  (those of the template). Judged as a fraction of the template's shorter side, so one threshold
  fits cloths of any size.
- ``stretch_mean``, ``stretch_max``: ``|L_e / L0_e - 1|`` over the template's edges ``e`` (``L`` the
  estimate's edge length, ``L0`` the rest length); cloth hardly stretches, so a large value means a
  torn or crumpled estimate even when the images agree.

A fit is ``"good"`` when every judged value passes :class:`QualitySettings`' thresholds, else
``"poor"``, with one short reason per failed threshold. The score needs no true mesh: it says whether
the estimate explains the images, not that it is the true shape (a fold hidden from the camera can be
wrong and still score well).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from sft.errors import InputError
from sft.geometry import edge_stretch
from sft.observation import Observation
from sft.settings import Settings, check_positive, check_range
from sft.template import Template

__all__ = ["QualitySettings", "fit_quality", "mask_iou"]


@dataclass(frozen=True)
class QualitySettings(Settings):
    """Thresholds below which a fit is ``"poor"``.

    The defaults pass the true mesh of the bundled fold (``sft.example_path("towel-fold")``) and
    ``hybrid``'s fit of it, and fail the flat template laid on it (method ``template``), whose
    silhouette misses the folded part.

    Attributes:
        min_silhouette_iou: the smallest IoU of the rendered and the observed masks, in (0, 1]:
            below it the estimate covers pixels that are not cloth, or misses cloth (a fold not
            made, a part out of place).
        max_depth_residual: the largest median |rendered - observed depth| over the pixels both
            cover, as a fraction of the template's shorter side: above it the estimate lies off the
            observed surface (the median ignores a few pixels at depth edges).
        max_stretch: the largest |edge length / rest length - 1| of any edge: above it the
            estimate is torn or crushed somewhere, which cloth does not do.
    """

    min_silhouette_iou: float = 0.85
    max_depth_residual: float = 0.02
    max_stretch: float = 0.3

    def _check(self) -> None:
        check_range("min_silhouette_iou", self.min_silhouette_iou, 0.0, 1.0, lo_open=True)
        check_positive("max_depth_residual", self.max_depth_residual)
        check_positive("max_stretch", self.max_stretch)


def mask_iou(a: torch.Tensor, b: torch.Tensor) -> float:
    """``|a & b| / |a | b|`` of two (H, W) bool masks; 0 when both are empty."""
    union = int((a | b).sum())
    return int((a & b).sum()) / union if union else 0.0


def fit_quality(obs: Observation, template: Template, vertices: torch.Tensor,
                settings: QualitySettings | None = None) -> dict:
    """Score the estimate ``vertices`` (V, 3) of ``template`` against ``obs``.

    Returns a JSON-ready dict: ``silhouette_iou``, ``depth_residual_median``, ``depth_residual_mean``
    (None, and not judged, when no pixel inside the observed mask has both depths; a ``note`` says
    so),
    ``stretch_mean``, ``stretch_max``, ``quality`` (``"good"`` or ``"poor"``), ``reasons`` (one short
    string per failed threshold, empty when good) and ``thresholds`` (the settings as JSON).

    Raises:
        InputError: ``vertices`` not of the template's shape (V, 3).
    """
    from sft.render.raycast import raycast_hits

    settings = QualitySettings() if settings is None else settings
    verts = vertices.detach().cpu().float()
    if verts.shape != template.verts.shape:
        raise InputError(f"vertices must have the template's shape {tuple(template.verts.shape)}, got {tuple(verts.shape)}")
    hits = raycast_hits(verts, template.faces, obs.camera)  # the geometry alone is compared
    est_mask, est_depth = torch.from_numpy(hits.mask), torch.from_numpy(hits.depth).float()
    obs_mask = obs.mask[0].cpu()
    iou = mask_iou(obs_mask, est_mask)
    obs_depth = obs.depth[0].cpu()
    both = obs_mask & est_mask & (obs_depth > 0) & (est_depth > 0)
    residual = (est_depth - obs_depth).abs()[both].double()

    stretch_mean, stretch_max = edge_stretch(verts, template.edges, template.rest_edge_lengths)
    out = {
        "silhouette_iou": float(iou),
        "depth_residual_median": float(residual.median()) if residual.numel() else None,
        "depth_residual_mean": float(residual.mean()) if residual.numel() else None,
        "stretch_mean": stretch_mean,
        "stretch_max": stretch_max,
    }
    reasons = []
    if not iou >= settings.min_silhouette_iou:
        reasons.append(f"silhouette IoU {iou:.3g} < {settings.min_silhouette_iou:g}")
    if out["depth_residual_median"] is None:
        out["note"] = ("no depth where the estimate meets the observed mask: depth residual not judged"
                       if (obs_depth[obs_mask] > 0).any() else "the observation has no depth: depth residual not judged")
    else:
        fraction = out["depth_residual_median"] / template.shorter_side
        if not fraction <= settings.max_depth_residual:  # NaN fails too
            reasons.append(f"median depth residual {100 * fraction:.3g}% of the shorter side > "
                           f"{100 * settings.max_depth_residual:g}%")
    if not out["stretch_max"] <= settings.max_stretch:
        reasons.append(f"edge stretch up to {out['stretch_max']:.3g} > {settings.max_stretch:g}")
    out.update(quality="poor" if reasons else "good", reasons=reasons, thresholds=settings.to_dict())
    return out
