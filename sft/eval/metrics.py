"""Per-sample accuracy of an estimate against the true cloth.

Geometric errors are in template units; :func:`evaluate` also reports the vertex errors as a
fraction of the template's shorter side, so that errors on cloths of different sizes compare.

Visibility: a vertex is *visible* when one of its faces shows in the exact render of the true mesh
(its face-id image); the others are *occluded* (under a fold, or on the far side of a curl).

Symmetry: on a template that looks the same under some relabellings of its vertices (a plain
sheet's half turn and mirrors, :meth:`sft.template.Template.symmetries`), an image cannot tell the
true labelling from a relabelled one, so :func:`evaluate` also gives the error up to those
relabellings (``symmetric_vertex_error``) beside the raw one.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from sft.geometry import chamfer_distance, face_normals
from sft.geometry import edge_stretch as geometry_edge_stretch
from sft.geometry.surface import sample_surface, visible_vertices
from sft.errors import InputError
from sft.observation import Observation
from sft.template import Template, check_symmetries

__all__ = [
    "vertex_errors", "symmetric_vertex_errors", "surface_chamfer", "hausdorff_distance",
    "normal_angle_error", "edge_stretch", "image_agreement", "evaluate",
]


def vertex_errors(estimate: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """Euclidean distance per vertex: (V,) for (V, 3) inputs (or (B, V) for (B, V, 3))."""
    if estimate.shape != truth.shape or estimate.shape[-1] != 3:
        raise ValueError(f"estimate and truth must share a shape (..., V, 3), got {tuple(estimate.shape)} and {tuple(truth.shape)}")
    return (estimate - truth).norm(dim=-1)


def symmetric_vertex_errors(
    estimate: torch.Tensor, truth: torch.Tensor, symmetries: torch.Tensor
) -> tuple[torch.Tensor, int]:
    """Per-vertex errors against the best relabelling of the truth.

    ``s* = argmin_s mean_i ||estimate_i - truth_{p_s[i]}||`` over the rows ``p_s`` of
    ``symmetries``, the first on ties (row 0, the identity, when the relabellings give equal errors).

    Args:
        estimate, truth: (V, 3) vertices.
        symmetries: (S, V) int64 vertex relabellings, as :meth:`sft.template.Template.symmetries`.

    Returns:
        ``(errors, s*)``: the (V,) distances ``||estimate_i - truth_{p_s*[i]}||`` and the row chosen.
    """
    if estimate.ndim != 2 or estimate.shape[-1] != 3 or estimate.shape != truth.shape:
        raise InputError(f"estimate and truth must share a shape (V, 3), got {tuple(estimate.shape)} and {tuple(truth.shape)}")
    check_symmetries(symmetries, estimate.shape[0])
    errors = (estimate[None] - truth[symmetries.to(truth.device)]).norm(dim=-1)  # (S, V)
    best = int(errors.mean(1).argmin())
    return errors[best], best


def surface_chamfer(estimate: torch.Tensor, truth: torch.Tensor, faces: torch.Tensor, *, points: int = 5000) -> float:
    """Symmetric Chamfer distance between the two surfaces: mean of the two mean nearest distances
    (not squared, so it is in template units) over ``points`` samples on each."""
    a = sample_surface(estimate, faces, points, seed=1)[None]
    b = sample_surface(truth, faces, points, seed=2)[None]
    res = chamfer_distance(a.double(), b.double(), squared=False)
    return float(0.5 * (res.x_to_y + res.y_to_x))


def hausdorff_distance(estimate: torch.Tensor, truth: torch.Tensor, faces: torch.Tensor) -> float:
    """Symmetric Hausdorff distance between the surfaces, by pymeshlab (vertices and faces sampled)."""
    import pymeshlab

    ms = pymeshlab.MeshSet()
    f = faces.numpy().astype(np.int32)
    ms.add_mesh(pymeshlab.Mesh(estimate.detach().double().numpy(), f), "estimate")
    ms.add_mesh(pymeshlab.Mesh(truth.detach().double().numpy(), f), "truth")
    worst = 0.0
    for sampled, target in ((0, 1), (1, 0)):
        out = ms.get_hausdorff_distance(sampledmesh=sampled, targetmesh=target, samplevert=True, sampleface=True,
                                        samplenum=max(1000, 4 * len(f)))
        worst = max(worst, float(out["max"]))
    return worst


def normal_angle_error(estimate: torch.Tensor, truth: torch.Tensor, faces: torch.Tensor) -> float:
    """Mean angle (degrees) between corresponding face normals (orientation-aware: a flipped layer counts)."""
    ne = face_normals(estimate[None].double(), faces)[0]
    nt = face_normals(truth[None].double(), faces)[0]
    cos = (ne * nt).sum(-1).clamp(-1.0, 1.0)
    return float(torch.rad2deg(torch.acos(cos)).mean())


def edge_stretch(verts: torch.Tensor, template: Template) -> tuple[float, float]:
    """(mean |L / L0 - 1|, max |L / L0 - 1|) of the edges against the template's rest lengths."""
    return geometry_edge_stretch(verts, template.edges, template.rest_edge_lengths)


def image_agreement(estimate: torch.Tensor, template: Template, obs: Observation) -> dict[str, float]:
    """Render the estimate exactly with the observation's camera and compare images.

    Returns ``depth_mae`` (mean |depth difference| over pixels where both have depth, inside the
    observed mask), ``mask_iou`` and ``rgb_ssim`` (scikit-image SSIM over the image).
    """
    from skimage.metrics import structural_similarity

    from sft.render.raycast import render_template

    r = render_template(template, obs.camera, estimate.detach().float().cpu())
    obs_mask = obs.mask[0].cpu()
    est_mask = r.mask[0, 0]
    both = obs_mask & est_mask & (obs.depth[0].cpu() > 0)
    depth_mae = float((r.depth[0, 0] - obs.depth[0].cpu()).abs()[both].mean()) if both.any() else math.nan
    union = (obs_mask | est_mask).sum()
    iou = float((obs_mask & est_mask).sum() / union) if union else math.nan
    ssim = structural_similarity(
        obs.rgb.cpu().permute(1, 2, 0).double().numpy(), r.rgb[0].permute(1, 2, 0).double().numpy(),
        channel_axis=2, data_range=1.0,
    )
    return {"depth_mae": depth_mae, "mask_iou": iou, "rgb_ssim": float(ssim)}


def evaluate(
    estimate: torch.Tensor,
    truth: torch.Tensor,
    template: Template,
    *,
    obs: Observation | None = None,
    face_ids: torch.Tensor | None = None,
    hausdorff: bool = True,
) -> dict[str, float | int]:
    """Every metric of one sample.

    Args:
        estimate, truth: (V, 3) vertices.
        template: the topology and rest lengths.
        obs: the observation; adds the image-space metrics.
        face_ids: face-id image of the *true* mesh's exact render (for visibility); computed from
            ``obs.camera`` when omitted and ``obs`` is given.
        hausdorff: compute the (slower) Hausdorff distance.

    Returns:
        name -> value. ``mean_vertex_error`` is against the true labelling;
        ``symmetric_vertex_error`` against the best of ``template.symmetries()`` (equal for a
        template with only the identity, never larger) and ``symmetry_index`` that row; both
        vertex errors also as ``*_fraction`` of the shorter side. The other metrics use the true
        labelling.
    """
    if estimate.shape != template.verts.shape:
        raise ValueError(f"estimate must have shape {tuple(template.verts.shape)}, got {tuple(estimate.shape)}")
    estimate = estimate.detach().cpu().double()
    truth = truth.detach().cpu().double()
    err = vertex_errors(estimate, truth)
    side = template.shorter_side
    out = {"mean_vertex_error": float(err.mean()), "max_vertex_error": float(err.max())}
    sym_err, sym_index = symmetric_vertex_errors(estimate, truth, template.symmetries())
    out["symmetric_vertex_error"] = float(sym_err.mean())
    if face_ids is None and obs is not None:
        from sft.render.raycast import raycast

        face_ids = raycast(truth.float(), template.faces, obs.camera).face_ids
    if face_ids is not None:
        vis = visible_vertices(face_ids, template.faces, template.num_verts)
        out["visible_vertex_error"] = float(err[vis].mean()) if vis.any() else math.nan
        out["occluded_vertex_error"] = float(err[~vis].mean()) if (~vis).any() else math.nan
        out["occluded_fraction"] = float((~vis).double().mean())
    for key in [k for k in out if k.endswith("vertex_error")]:
        out[key.replace("vertex_error", "vertex_error_fraction")] = out[key] / side
    out["symmetry_index"] = sym_index
    out["chamfer"] = surface_chamfer(estimate, truth, template.faces)
    if hausdorff:
        out["hausdorff"] = hausdorff_distance(estimate, truth, template.faces)
    out["normal_angle_deg"] = normal_angle_error(estimate, truth, template.faces)
    out["edge_stretch_mean"], out["edge_stretch_max"] = edge_stretch(estimate, template)
    if obs is not None:
        out.update(image_agreement(estimate, template, obs))
    return out
