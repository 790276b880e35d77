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
- temporal (tracking): mean squared distance / s^2 of each vertex from a prior shape, the motion
  model's prediction from the previous frames (:mod:`sft.pipeline.track`); with a constant-velocity
  prediction it penalises the vertices' acceleration. 0 without a prior.

Robust penalties (:class:`RobustSettings`, off by default): the pixel terms (rgb, depth, normals)
and both directions of the Chamfer term can take each squared residual ``r2`` through
:func:`robust_penalty` instead: Huber, ``r2`` up to ``c^2`` and ``2 c |r| - c^2`` beyond (a
quadratic core, linear tails), or Geman-McClure, ``r2 c^2 / (r2 + c^2)`` (flat tails; its scale
annealed from a wide start). Both equal ``r2`` for small residuals, so a fit whose residuals all
lie within ``c`` is the squared fit; a pixel or point far off (a flying pixel, a wrong segment, a
distractor's edge) pulls with a bounded force (Huber) or none (Geman-McClure).

A depth-only observation has no colour: the terms of :data:`COLOUR_TERMS` are off there (the
refinement sets their weights to 0 and does not compute them), and the landmarks, which come from
texture matches, are empty.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import cached_property
from typing import Callable

import torch

from sft.geometry import chamfer_distance, edge_lengths, laplacian_smoothing
from sft.settings import Settings, check_choice, check_positive, check_range

__all__ = ["LossWeights", "PAPER_WEIGHTS", "DEFAULT_WEIGHTS", "WIDE_WEIGHTS", "LossTerm", "TermInputs", "TERMS",
           "SCHEDULES", "COLOUR_TERMS", "ROBUST_KINDS", "RobustSettings", "robust_penalty", "evaluate_terms",
           "refinement_losses", "term_names"]

SCHEDULES = ("constant", "anneal", "fade")
# The terms that compare colours (the observed RGB image): off for a depth-only observation.
COLOUR_TERMS = ("rgb", "rgb_coarse", "flow")
ROBUST_KINDS = ("none", "huber", "geman-mcclure")


def robust_penalty(r2: torch.Tensor, scale: float, kind: str) -> torch.Tensor:
    """Elementwise robust cost of squared residuals.

    Args:
        r2: (...) squared residuals, >= 0.
        scale: ``c`` > 0, in the residual's units.
        kind: ``'none'``: ``r2``; ``'huber'``: ``r2`` where ``r2 <= c^2``, else ``2 c sqrt(r2) - c^2``
            (twice the Huber function of ``|r|``, continuous with its slope); ``'geman-mcclure'``:
            ``r2 c^2 / (r2 + c^2)``.

    Returns:
        (...) the costs, same shape and dtype as ``r2``; the gradient is finite at ``r2 = 0``.
    """
    if kind == "none":
        return r2
    c2 = scale * scale
    if kind == "huber":
        far = r2 > c2
        # sqrt only where r2 > c^2 > 0: no infinite slope at 0 in either branch of the where
        root = torch.sqrt(torch.where(far, r2, torch.full_like(r2, c2)))
        return torch.where(far, 2.0 * scale * root - c2, r2)
    if kind == "geman-mcclure":
        return r2 * c2 / (r2 + c2)
    raise ValueError(f"unknown robust penalty {kind!r}")


@dataclass(frozen=True)
class RobustSettings(Settings):
    """Robust penalties on the refinement's pixel and Chamfer terms (see the module notes).

    Attributes:
        kind: ``'none'`` (squared residuals, the report's), ``'huber'`` or ``'geman-mcclure'``.
        depth: the depth term's scale ``c``, in shorter sides.
        normals: the normals term's, on the difference of unit normals (0 to 2).
        rgb: the rgb term's, on the colour difference (channels in [0, 1]).
        chamfer: the Chamfer term's, on point distances in shorter sides.
        anneal: Geman-McClure only: the scales start ``anneal`` times larger and fall geometrically
            to the above over the landmarks' anneal share of the run (graduated non-convexity:
            a far start still feels every pixel); 1: fixed.
    """

    kind: str = "none"
    depth: float = 0.02
    normals: float = 0.3
    rgb: float = 0.3
    chamfer: float = 0.03
    anneal: float = 4.0

    def _check(self) -> None:
        check_choice("robust.kind", self.kind, ROBUST_KINDS)
        for name in ("depth", "normals", "rgb", "chamfer"):
            check_positive(f"robust.{name}", getattr(self, name))
        check_range("robust.anneal", self.anneal, 1.0, math.inf)


@dataclass(frozen=True)
class LossWeights(Settings):
    """The weight of each refinement term (one field per entry of :data:`TERMS`); 0 turns it off."""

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
    temporal: float = 0.0

    def _check(self) -> None:
        for name, value in self.to_dict().items():
            check_positive(f"weights.{name}", value, allow_zero=True)


PAPER_WEIGHTS = LossWeights()  # the report's (rgb 0.2, depth 1, normals 0.1, chamfer 1, smooth 0.01)
# landmarks act only when the refinement is given texture matches (`hybrid` does, `optimize` does not).
DEFAULT_WEIGHTS = LossWeights(rgb=0.2, depth=1.0, normals=0.1, silhouette=1.0, chamfer=1.0, smooth=0.01, edge=10.0, table=10.0,
                              landmarks=10.0)
# The default plus the two wide-reach terms: window-averaged colours and optical-flow correspondences
# (the flow term acts only when the refinement is told how often to recompute them, `flow_every`).
WIDE_WEIGHTS = replace(DEFAULT_WEIGHTS, rgb_coarse=10.0, flow=300.0)


@dataclass
class TermInputs:
    """What every term sees at one step of the refinement: B estimates of one observation (B is 1
    but in a batch of starts, :func:`sft.refine.refine.refine_batch`); each term gives one value per
    estimate.

    Attributes:
        verts: (B, V, 3) the estimates.
        rendered: their :class:`~sft.render.splat.SplatOutput`.
        images: the observation's ``rgb`` (1, 3, H, W), ``depth`` (1, 1, H, W), ``normals``
            (1, 3, H, W) and ``mask`` (1, 1, H, W) bool.
        observed_points: (1, P, 3) back-projected observed depth, or None (no depth).
        surface_points: (B, Q, 3) points on the estimates' surfaces, or None.
        faces, edges, rest_lengths: the template's topology and rest edge lengths.
        scale: the template's shorter side.
        landmarks: ``(corners, bary, points)``: (M, 3) vertex ids of each matched face, (M, 3) its
            barycentric coordinates, (1, M, 3) the observed world points; None: no landmark term.
        landmark_sigma: the landmarks' Geman-McClure scale now, in shorter sides.
        coarse_sigma: the ``rgb_coarse`` term's Gaussian window, in pixels.
        flow: ``(corners, bary, points)`` of the optical-flow correspondences, or None; or a list
            of B of them, each estimate's own.
        flow_sigma: the flow term's Geman-McClure scale, in shorter sides.
        robust: the pixel and Chamfer terms' :class:`RobustSettings` (None: squared residuals).
        robust_factor: the factor on its scales now (Geman-McClure's anneal; 1 at the end).
        surface_weights: (B, Q) weights of the surface points in the Chamfer term's surface-to-
            observation direction (0: a point over a depth hole, which neither pulls nor pushes);
            None: all 1.
        prior: (1, V, 3) the shape the ``temporal`` term ties the estimate to, or None (no term).
    """

    verts: torch.Tensor
    rendered: object
    images: dict
    observed_points: torch.Tensor | None
    surface_points: torch.Tensor | None
    faces: torch.Tensor
    edges: torch.Tensor
    rest_lengths: torch.Tensor
    scale: float
    landmarks: tuple | None = None
    landmark_sigma: float = 0.05
    coarse_sigma: float = 4.0
    flow: tuple | None = None
    flow_sigma: float = 0.1
    robust: RobustSettings | None = None
    robust_factor: float = 1.0
    surface_weights: torch.Tensor | None = None
    prior: torch.Tensor | None = None

    def penalty(self, r2: torch.Tensor, term: str) -> torch.Tensor:
        """``r2`` through the robust penalty of ``term`` (one of depth, normals, rgb, chamfer)."""
        if self.robust is None or self.robust.kind == "none":
            return r2
        return robust_penalty(r2, getattr(self.robust, term) * self.robust_factor, self.robust.kind)

    @cached_property
    def compared(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(weight (B, 1, H, W), count (B,))``: the pixels where the observation has valid depth inside
        its mask and the estimate is drawn, and how many there are (at least 1); with
        ``images["edge_weight"]`` (the refinement's ``edge_band``) each pixel counts that much."""
        valid = (self.images["mask"] & (self.images["depth"] > 0)).to(self.verts.dtype)
        seen = self.rendered.silhouette.detach() > 0.5
        both = valid * seen.to(self.verts.dtype)
        if "edge_weight" in self.images:
            both = both * self.images["edge_weight"].to(both.dtype)
        return both, both.flatten(1).sum(1).clamp(min=1.0)


@dataclass(frozen=True)
class LossTerm:
    """One refinement term.

    Attributes:
        name: its key in :class:`LossWeights` and in the refinement's history.
        fn: ``fn(inputs: TermInputs) -> (B,) tensor``, unweighted, one value per estimate.
        schedule: ``'constant'``; ``'anneal'``: its robust scale falls over the first part of the
            run (the landmarks); ``'fade'``: its weight falls linearly to 0 at the refinement's
            ``wide_until`` (a wide basin first, the other terms' fit at the end).
        lazy: not computed while its weight is 0 (it then reads 0 in the history); the other terms
            are always computed, so the history shows them.
    """

    name: str
    fn: Callable[[TermInputs], torch.Tensor]
    schedule: str = "constant"
    lazy: bool = False

    def __post_init__(self) -> None:
        check_choice(f"schedule of term {self.name!r}", self.schedule, SCHEDULES)


def _masked_mean(diff2: torch.Tensor, inputs: TermInputs) -> torch.Tensor:
    both, count = inputs.compared
    return (diff2 * both).flatten(1).sum(1) / count


def _rgb(x: TermInputs) -> torch.Tensor:
    return _masked_mean(x.penalty(((x.rendered.rgb - x.images["rgb"]) ** 2).sum(1, keepdim=True), "rgb"), x)


def _depth(x: TermInputs) -> torch.Tensor:
    return _masked_mean(x.penalty(((x.rendered.depth - x.images["depth"]) / x.scale) ** 2, "depth"), x)


def _normals(x: TermInputs) -> torch.Tensor:
    return _masked_mean(x.penalty(((x.rendered.normals - x.images["normals"]) ** 2).sum(1, keepdim=True), "normals"), x)


def _silhouette(x: TermInputs) -> torch.Tensor:
    return ((x.rendered.silhouette - x.images["mask"].to(x.verts.dtype)) ** 2).flatten(1).mean(1)


def _smooth(x: TermInputs) -> torch.Tensor:
    return laplacian_smoothing(x.verts, x.faces, method="uniform", edges=x.edges) / x.scale


def _edge(x: TermInputs) -> torch.Tensor:
    return ((edge_lengths(x.verts, x.edges) / x.rest_lengths - 1.0) ** 2).mean(-1)


def _table(x: TermInputs) -> torch.Tensor:
    return (torch.relu(-x.verts[..., 2] / x.scale) ** 2).mean(-1)


def _rgb_coarse(x: TermInputs) -> torch.Tensor:
    both, count = x.compared
    return _coarse_rgb(x.rendered.rgb, x.images["rgb"], both, x.coarse_sigma) / count


def _chamfer(x: TermInputs) -> torch.Tensor:
    if x.observed_points is None or x.surface_points is None or x.observed_points.shape[1] == 0:
        return x.verts.new_zeros(x.verts.shape[0])
    surf = x.surface_points / x.scale
    obs = (x.observed_points / x.scale).expand(surf.shape[0], -1, -1)  # one observation for every mesh
    robust = x.robust is not None and x.robust.kind != "none"
    if not robust:
        return chamfer_distance(obs, surf, y_weights=x.surface_weights, reduction="none").distance
    res = chamfer_distance(obs, surf)  # the neighbours; the costs from them, robustly
    to_surface = ((obs - torch.gather(surf, 1, res.x_nn[..., None].expand(-1, -1, 3))) ** 2).sum(-1)
    to_obs = ((surf - torch.gather(obs, 1, res.y_nn[..., None].expand(-1, -1, 3))) ** 2).sum(-1)
    w = torch.ones_like(to_obs) if x.surface_weights is None else x.surface_weights.to(to_obs.dtype)
    back = (x.penalty(to_obs, "chamfer") * w).sum(-1) / w.sum(-1).clamp(min=1e-12)
    return x.penalty(to_surface, "chamfer").mean(-1) + back


def _landmarks(x: TermInputs) -> torch.Tensor:
    return _landmark_cost(x.verts, x.landmarks, x.landmark_sigma, x.scale)


def _flow(x: TermInputs) -> torch.Tensor:
    if isinstance(x.flow, list):  # each mesh its own correspondences (a batch of starts)
        return torch.cat([_landmark_cost(x.verts[i:i + 1], f, x.flow_sigma, x.scale) for i, f in enumerate(x.flow)])
    return _landmark_cost(x.verts, x.flow, x.flow_sigma, x.scale)


def _temporal(x: TermInputs) -> torch.Tensor:
    if x.prior is None:
        return x.verts.new_zeros(x.verts.shape[0])
    return (((x.verts - x.prior.to(x.verts.dtype)) / x.scale) ** 2).sum(-1).mean(-1)


# Every term, in the order the refinement computes and sums them. Adding a term: its function
# here, its entry in TERMS, its weight in LossWeights, and a test.
TERMS: tuple[LossTerm, ...] = (
    LossTerm("rgb", _rgb),
    LossTerm("depth", _depth),
    LossTerm("normals", _normals),
    LossTerm("silhouette", _silhouette),
    LossTerm("smooth", _smooth),
    LossTerm("edge", _edge),
    LossTerm("table", _table),
    LossTerm("rgb_coarse", _rgb_coarse, schedule="fade", lazy=True),
    LossTerm("chamfer", _chamfer),
    LossTerm("landmarks", _landmarks, schedule="anneal", lazy=True),
    LossTerm("flow", _flow, schedule="fade", lazy=True),
    LossTerm("temporal", _temporal, lazy=True),
)


def term_names() -> tuple[str, ...]:
    """The names of :data:`TERMS`, in order."""
    return tuple(t.name for t in TERMS)


def evaluate_terms(inputs: TermInputs, factors: dict[str, float], *, off: tuple[str, ...] = ()) -> dict[str, torch.Tensor]:
    """Each term's unweighted values (B,); a lazy term whose ``factors[name]`` (weight x schedule) is 0,
    and every term named in ``off`` (the :data:`COLOUR_TERMS` of a depth-only observation), reads 0
    without being computed."""
    out = {}
    for term in TERMS:
        if term.name in off or (term.lazy and factors.get(term.name, 0.0) <= 0.0):
            out[term.name] = inputs.verts.new_zeros(inputs.verts.shape[0])
        else:
            out[term.name] = term.fn(inputs)
    return out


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
    """Every term of :data:`TERMS`, unweighted, each a scalar for one mesh (B = 1), else (B,) (the
    arguments are the fields of :class:`TermInputs`). ``coarse_sigma=None`` leaves the ``rgb_coarse`` term out (it reads 0);
    ``landmarks`` or ``flow`` None (or with M = 0) make their terms 0."""
    inputs = TermInputs(verts, rendered, obs_images, observed_points, surface_points, faces, edges, rest_lengths, scale,
                        landmarks, landmark_sigma, 4.0 if coarse_sigma is None else coarse_sigma, flow, flow_sigma)
    terms = evaluate_terms(inputs, {"rgb_coarse": 0.0 if coarse_sigma is None else 1.0, "landmarks": 1.0, "flow": 1.0})
    return {k: v[0] if len(v) == 1 else v for k, v in terms.items()}


def _landmark_cost(verts, landmarks, sigma: float, scale: float) -> torch.Tensor:
    """(B,) mean Geman-McClure cost of the distances (/ ``scale``) between each mesh's surface points
    and their targets."""
    if landmarks is None or landmarks[0].shape[0] == 0:
        return verts.new_zeros(verts.shape[0])
    corners, bary, points = landmarks
    surface = torch.einsum("mk,bmkc->bmc", bary.to(verts.dtype), verts[:, corners])
    r2 = ((surface - points.to(verts.dtype)) ** 2).sum(-1) / scale**2
    return (r2 * sigma**2 / (r2 + sigma**2)).mean(-1)


def _coarse_rgb(rendered: torch.Tensor, observed: torch.Tensor, weight: torch.Tensor, sigma: float) -> torch.Tensor:
    """Squared difference of the two images' colours averaged over a Gaussian window of ``sigma``
    pixels inside ``weight`` (normalised convolution), summed over the pixels in ``weight``, per
    image (B,): the
    cloth's slowly varying base colours say which part of it lies where over a wider reach than
    the texture's fine detail. Computed on 2 x 2 block means at half the window, the three images
    in one separable filtering (cheaper than a full-resolution Gaussian blur of each)."""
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
    return 4.0 * ((diff**2).sum(1, keepdim=True) * wp).flatten(1).sum(1)
