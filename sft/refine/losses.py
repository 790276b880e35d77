r"""Refinement losses (report section 3.2) and two additions, all scale-aware (template units).

With the estimate rendered by :func:`sft.render.splat.splat` and ``s`` the template's shorter side:

- pixel terms (eq. 8), mean squared difference over the pixels where the observation has valid
  depth inside its mask: RGB, depth / s, normals;
- silhouette: mean squared difference of the rendered silhouette and the observed mask;
- Chamfer (eq. 9): between the observed points (back-projected depth) and points on the estimate's
  surface (the splat samples), squared distances / s^2, both directions;
- smoothing (eq. 10): the uniform Laplacian's mean norm / s (``sft.geometry.laplacian_smoothing``);
- edge (beyond the report): mean (L / L0 - 1)^2 over the edges, the metric-preservation term that
  a prototype found to matter most, with RGB;
- table (beyond the report): mean of relu(-z / s)^2, the cloth stays above the table z = 0;
- landmarks (beyond the report): texture matches (:func:`sft.classical.matching.texture_matches`) tie surface
  points to observed 3D points; mean Geman-McClure cost of their distances / s at scale ``sigma``,
  ``r^2 sigma^2 / (r^2 + sigma^2)``: quadratic near zero, flat for matches far beyond ``sigma``, so a
  wrong match cannot drag the surface. The pixel and Chamfer terms only see where the surface is,
  not which part of the cloth is there; the landmarks say which.
- rgb_coarse (beyond the report): the RGB term on colours averaged over a Gaussian window of
  ``coarse_sigma`` pixels inside the compared pixels: the texture's slowly varying base colours keep
  a slope where the fine texture's term has flattened out (a slide of a few pixels or more).
- flow (beyond the report): the landmarks' cost on dense correspondences from optical flow between
  the estimate's exact render and the observed image (:mod:`sft.refine.flow`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import torch

from sft.geometry import chamfer_distance, edge_lengths, laplacian_smoothing

__all__ = ["LossWeights", "PAPER_WEIGHTS", "DEFAULT_WEIGHTS", "WIDE_WEIGHTS", "refinement_losses"]


@dataclass(frozen=True)
class LossWeights:
    rgb: float = 0.2
    depth: float = 1.0
    normals: float = 0.1
    silhouette: float = 0.0
    chamfer: float = 1.0
    smooth: float = 0.01
    edge: float = 0.0
    table: float = 0.0
    landmarks: float = 0.0
    rgb_coarse: float = 0.0
    flow: float = 0.0

    def to_dict(self) -> dict:
        return asdict(self)


PAPER_WEIGHTS = LossWeights()  # the report's (rgb 0.2, depth 1, normals 0.1, chamfer 1, smooth 0.01)
# landmarks act only when the refinement is given texture matches (`hybrid` does, `optimize` does not).
DEFAULT_WEIGHTS = LossWeights(rgb=0.2, depth=1.0, normals=0.1, silhouette=1.0, chamfer=1.0, smooth=0.01, edge=10.0, table=10.0,
                              landmarks=10.0)
# The default plus the two wide-reach terms: window-averaged colours and optical-flow correspondences
# (the flow term acts only when `refine` is told how often to recompute them, `flow_every`); `hybrid`'s.
WIDE_WEIGHTS = replace(DEFAULT_WEIGHTS, rgb_coarse=10.0, flow=300.0)


def refinement_losses(
    verts: torch.Tensor,
    rendered,
    obs_images: dict[str, torch.Tensor],
    observed_points: torch.Tensor | None,
    surface_points: torch.Tensor | None,
    *,
    faces: torch.Tensor,
    edges: torch.Tensor,
    rest_lengths: torch.Tensor,
    scale: float,
    landmarks: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
    landmark_sigma: float = 0.05,
    coarse_sigma: float | None = 4.0,
    flow: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
    flow_sigma: float = 0.1,
) -> dict[str, torch.Tensor]:
    """Every term, unweighted, each a scalar.

    Args:
        verts: (1, V, 3) the estimate.
        rendered: its :class:`~sft.render.splat.SplatOutput`.
        obs_images: ``rgb`` (1, 3, H, W), ``depth`` (1, 1, H, W), ``normals`` (1, 3, H, W),
            ``mask`` (1, 1, H, W) bool.
        observed_points: (1, P, 3) back-projected observed depth, or None (no depth).
        surface_points: (1, Q, 3) points on the estimate's surface.
        faces, edges, rest_lengths: the template's topology and rest edge lengths.
        scale: the template's shorter side.
        landmarks: ``(corners, bary, points)``: (M, 3) vertex ids of each matched face, (M, 3) its
            barycentric coordinates, (M, 3) the observed world points; None or M = 0: the term is 0.
        landmark_sigma: the Geman-McClure scale, in shorter sides.
        coarse_sigma: the ``rgb_coarse`` term's Gaussian window, in pixels; None: the term is 0
            (and not computed: about 5 ms an iteration at 128 x 128).
        flow: ``(corners, bary, points)`` of the optical-flow correspondences
            (:func:`sft.refine.flow.flow_matches`), scored like the landmarks at ``flow_sigma``.
    """
    mask = obs_images["mask"]
    valid = (mask & (obs_images["depth"] > 0)).to(verts.dtype)
    seen = rendered.silhouette.detach() > 0.5  # compare only where the estimate is drawn
    both = valid * seen.to(verts.dtype)
    n_both = both.sum().clamp(min=1.0)
    out = {
        "rgb": (((rendered.rgb - obs_images["rgb"]) ** 2).sum(1, keepdim=True) * both).sum() / n_both,
        "depth": ((((rendered.depth - obs_images["depth"]) / scale) ** 2) * both).sum() / n_both,
        "normals": (((rendered.normals - obs_images["normals"]) ** 2).sum(1, keepdim=True) * both).sum() / n_both,
        "silhouette": ((rendered.silhouette - mask.to(verts.dtype)) ** 2).mean(),
        "smooth": laplacian_smoothing(verts, faces, method="uniform", edges=edges).mean() / scale,
        "edge": ((edge_lengths(verts, edges) / rest_lengths - 1.0) ** 2).mean(),
        "table": (torch.relu(-verts[..., 2] / scale) ** 2).mean(),
    }
    out["rgb_coarse"] = (_coarse_rgb(rendered.rgb, obs_images["rgb"], both, coarse_sigma) / n_both
                         if coarse_sigma is not None else verts.new_zeros(()))
    if observed_points is not None and surface_points is not None and observed_points.shape[1] > 0:
        res = chamfer_distance(observed_points / scale, surface_points / scale)
        out["chamfer"] = res.distance.mean()
    else:
        out["chamfer"] = verts.new_zeros(())
    out["landmarks"] = _landmark_cost(verts, landmarks, landmark_sigma, scale)
    out["flow"] = _landmark_cost(verts, flow, flow_sigma, scale)
    return out


def _landmark_cost(verts, landmarks, sigma: float, scale: float) -> torch.Tensor:
    """Mean Geman-McClure cost of the distances (/ ``scale``) between surface points and their targets."""
    if landmarks is None or landmarks[0].shape[0] == 0:
        return verts.new_zeros(())
    corners, bary, points = landmarks
    surface = torch.einsum("mk,bmkc->bmc", bary.to(verts.dtype), verts[:, corners])
    r2 = ((surface - points.to(verts.dtype)) ** 2).sum(-1) / scale**2
    return (r2 * sigma**2 / (r2 + sigma**2)).mean()


def _coarse_rgb(rendered: torch.Tensor, observed: torch.Tensor, weight: torch.Tensor, sigma: float) -> torch.Tensor:
    """Squared difference of the two images' colours averaged over a Gaussian window of ``sigma``
    pixels inside ``weight`` (normalised convolution), summed over the pixels in ``weight``: the
    cloth's slowly varying base colours say which part of it lies where over a wider reach than
    the texture's fine detail. Computed on 2 x 2 block means at half the window, the three images
    in one separable filtering (at full resolution through ``gaussian_blur2d`` a 4-pixel window
    cost 6 ms a step at 128 x 128; this way about 1.5 ms)."""
    import torch.nn.functional as F
    from kornia.filters import filter2d_separable, get_gaussian_kernel1d

    h, w = (weight.shape[-2] // 2) * 2, (weight.shape[-1] // 2) * 2
    pool = lambda x: F.avg_pool2d(x[..., :h, :w], 2)  # noqa: E731
    s = sigma / 2.0
    kernel = get_gaussian_kernel1d(2 * int(3 * s) + 1, s, device=rendered.device, dtype=rendered.dtype)
    wp = pool(weight)
    stack = torch.cat([pool(rendered * weight), pool(observed.to(rendered.dtype) * weight), wp], dim=1)
    ours, theirs, norm = filter2d_separable(stack, kernel, kernel, border_type="constant").split([3, 3, 1], dim=1)
    diff = (ours - theirs) / norm.clamp(min=1e-3)
    return 4.0 * ((diff**2).sum(1, keepdim=True) * wp).sum()
