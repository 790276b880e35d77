"""Shape refinement by differentiable rendering: Adam over the vertices (report section 3.2).

``refine(obs, template, init_vertices)`` starts from any initial shape (the template placed by
rigid ICP for the ``optimize`` method, DeformNet's prediction for ``hybrid``), renders it with the
splat renderer and minimises the weighted losses of :mod:`sft.refine.losses`, with early stopping
on a loss plateau and an iteration cap.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from sft.observation import Observation
from sft.refine.losses import DEFAULT_WEIGHTS, WIDE_WEIGHTS, PAPER_WEIGHTS, LossWeights, refinement_losses
from sft.render.splat import SplatSettings, face_samples, splat
from sft.template import Template

__all__ = ["RefineResult", "refine", "resolve_weights"]

_WIDE = ("rgb_coarse", "flow")  # terms with a wide reach and a coarse end, faded out by `wide_until`
_PRESETS = {"default": DEFAULT_WEIGHTS, "paper": PAPER_WEIGHTS, "wide": WIDE_WEIGHTS}


@dataclass
class RefineResult:
    """Attributes: ``vertices`` (V, 3), ``history`` (per iteration, total and each term),
    ``iterations`` run, whether it ``converged`` (plateau) before the cap, and ``used_depth``
    (False when the observation had no valid depth: RGB and silhouette terms only)."""

    vertices: torch.Tensor
    history: list[dict] = field(default_factory=list)
    iterations: int = 0
    converged: bool = False
    used_depth: bool = True


def resolve_weights(weights: LossWeights | str) -> LossWeights:
    """``weights`` itself, or the preset it names ({'default', 'paper', 'wide'})."""
    if isinstance(weights, str):
        if weights not in _PRESETS:
            raise ValueError(f"weights must be a LossWeights or one of {sorted(_PRESETS)}, got {weights!r}")
        return _PRESETS[weights]
    return weights


def refine(
    obs: Observation,
    template: Template,
    init_vertices: torch.Tensor,
    *,
    weights: LossWeights | str = "default",
    iterations: int = 300,
    lr: float | None = None,
    patience: int = 30,
    min_improvement: float = 1e-4,
    settings: SplatSettings = SplatSettings(),
    max_points: int = 1500,
    coarse_fraction: float = 0.0,
    matches=None,
    landmark_sigma: tuple[float, float] = (0.25, 0.025),
    landmark_anneal: float = 0.3,
    rgb_sigma: float = 4.0,
    flow_every: int = 0,
    flow_sigma: float = 0.1,
    wide_until: float = 1.0,
    progress: bool = False,
) -> RefineResult:
    """Refine ``init_vertices`` (V, 3) to explain ``obs``.

    Args:
        weights: a :class:`LossWeights` or a preset name {'default', 'paper', 'wide'}.
        iterations: cap on Adam steps.
        lr: Adam step (default 0.005 of the template's shorter side).
        patience, min_improvement: stop when the best loss has not improved by ``min_improvement``
            (relative) for ``patience`` iterations, counted once the objective stops changing (the
            landmark scale has fallen and the wide-reach terms have faded out): before that a
            rise is the objective's, not the fit's. Counted from the first step, 4 of the first
            200 `paper` samples stopped after 31 steps at 0.033 (0.010 when run to the cap).
        coarse_fraction: share of the iterations run at half the image resolution first (0: none).
            Off by default: on the first 4 ``paper`` test samples, 0.3 raised the error from
            0.013-0.19 to 0.047-0.27 (fewer fine steps, and the coarse images blur the texture).
        max_points: observed points kept for the Chamfer term (a fixed, seeded subset): the
            nearest-neighbour search dominates an iteration's cost otherwise.
        matches: texture matches (:class:`sft.geometry.correspondences.Matches`) for the ``landmarks`` term; those
            without depth are left out. None: no landmark term.
        landmark_sigma: the term's robust scale (in shorter sides) at the first iteration and from
            ``landmark_anneal`` of the cap on, lowered geometrically in between (graduated
            non-convexity: far-off starts feel every match, the end trusts only those that agree).
            While it falls the loss falls with it, so the plateau stop waits for its end: 0.3 rather
            than 1 let 3 of 8 `paper` samples stop early (180-255 steps) at the same errors.
        rgb_sigma: window (Gaussian sigma, pixels) of the ``rgb_coarse`` term's colour averages.
        flow_every: recompute the ``flow`` term's correspondences (:func:`sft.refine.flow.flow_matches`,
            from the current estimate's render) every this many iterations; 0: no flow term.
        flow_sigma: the flow term's Geman-McClure scale, in shorter sides.
        wide_until: the ``rgb_coarse`` and ``flow`` terms' weights fall linearly to 0 at this share
            of the cap (1: never): they widen the basin, and the end is the other terms' fit.
    """
    from tqdm import tqdm

    from sft.pointcloud import observed_points
    from sft.refine.flow import flow_matches

    weights = resolve_weights(weights)
    init = torch.as_tensor(init_vertices, dtype=torch.float32)
    if init.shape != template.verts.shape:
        raise ValueError(f"init_vertices must have shape {tuple(template.verts.shape)}, got {tuple(init.shape)}")
    if not obs.mask.any():
        raise ValueError("the observation's mask is empty: there is nothing to refine against")
    if not (len(landmark_sigma) == 2 and all(x > 0 for x in landmark_sigma)):
        raise ValueError(f"landmark_sigma must be two positive scales (first, last), got {landmark_sigma!r}")
    if not 0.0 < landmark_anneal <= 1.0:
        raise ValueError(f"landmark_anneal must lie in (0, 1], got {landmark_anneal!r}")
    if not (isinstance(flow_every, int) and flow_every >= 0):
        raise ValueError(f"flow_every must be an integer >= 0 (0: no flow term), got {flow_every!r}")
    if not 0.0 < wide_until <= 1.0:
        raise ValueError(f"wide_until must lie in (0, 1], got {wide_until!r}")
    if flow_sigma <= 0 or rgb_sigma <= 0:
        raise ValueError(f"flow_sigma and rgb_sigma must be positive, got {flow_sigma!r}, {rgb_sigma!r}")
    scale = template.shorter_side
    lr = 0.005 * scale if lr is None else lr
    levels = {1: (obs.camera, _images(obs, 1))}
    if coarse_fraction > 0 and min(obs.height, obs.width) >= 32:
        levels[2] = (_scaled_camera(obs.camera, 2), _images(obs, 2))
    pts = observed_points(obs, normals=False).points
    has_depth = len(pts) > 0
    w = weights.to_dict()
    if not has_depth:  # no depth: RGB and silhouette terms only, and say so in the history
        w.update(depth=0.0, chamfer=0.0, normals=0.0, silhouette=max(w["silhouette"], 1.0))
    if len(pts) > max_points:
        keep = torch.randperm(len(pts), generator=torch.Generator().manual_seed(0))[:max_points]
        pts = pts[keep]
    observed = pts[None] if has_depth else None
    landmarks = _as_landmarks(matches, template) if matches is not None and w["landmarks"] > 0 else None
    flow = None
    sigma0, sigma1 = landmark_sigma
    anneal_steps = max(1.0, landmark_anneal * (iterations - 1))
    bary = face_samples(1)  # one surface point per face (its centroid) for the Chamfer term
    texture = template.texture_tensor()
    edges, rest = template.edges, template.rest_edge_lengths
    verts = init.clone()[None].requires_grad_()
    opt = torch.optim.Adam([verts], lr=lr)
    # Cosine decay to a tenth of the step: large moves first, then settle into the details.
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(1, iterations), eta_min=0.1 * lr)
    best, best_verts, since = float("inf"), init.clone(), 0
    history = []
    switch = int(coarse_fraction * iterations)
    # The step from which the objective is fixed: losses before it are not compared.
    wide_active = wide_until < 1.0 and (w["rgb_coarse"] > 0 or (w["flow"] > 0 and flow_every > 0))
    fixed_from = max(switch if 2 in levels else 0, int(anneal_steps) if landmarks is not None and sigma0 != sigma1 else 0,
                     int(wide_until * iterations) if wide_active else 0)
    bar = tqdm(range(iterations), disable=not progress, unit="it")
    it = 0
    for it in bar:
        opt.zero_grad()
        # Coarse to fine: the first iterations at half resolution (wider basins, cheaper steps).
        coarse = 2 in levels and it < switch
        camera, images = levels[2] if coarse else levels[1]
        # The wide-reach terms guide the first part only; the end is the default objective's fit
        # (and once faded out they are not computed).
        fade = max(0.0, 1.0 - it / max(1.0, wide_until * iterations)) if wide_until < 1.0 else 1.0
        if fade == 0.0:
            flow = None
        elif flow_every > 0 and w["flow"] > 0 and it % flow_every == 0:
            flow = _as_landmarks(flow_matches(obs, template, verts.detach()[0]), template)
        rendered = splat(verts, template.faces, camera, uvs=template.uvs, texture=texture, settings=settings)
        surface = torch.einsum("sk,bfkc->bfsc", bary, verts[:, template.faces]).reshape(1, -1, 3)
        terms = refinement_losses(verts, rendered, images, observed, surface, faces=template.faces, edges=edges,
                                  rest_lengths=rest, scale=scale, landmarks=landmarks,
                                  landmark_sigma=sigma0 * (sigma1 / sigma0) ** min(1.0, it / anneal_steps),
                                  coarse_sigma=rgb_sigma if w["rgb_coarse"] > 0 and fade > 0 else None, flow=flow,
                                  flow_sigma=flow_sigma)
        total = sum(w[k] * (fade if k in _WIDE else 1.0) * v for k, v in terms.items())
        total.backward()
        opt.step()
        sched.step()
        value = float(total.detach())
        history.append({"total": value, **{k: float(v.detach()) for k, v in terms.items()}})
        if it < fixed_from:
            # No plateau stop (nor a best to keep) while the objective changes or before the fine level.
            best, best_verts, since = float("inf"), verts.detach()[0].clone(), 0
        elif value < best * (1.0 - min_improvement):
            best, best_verts, since = value, verts.detach()[0].clone(), 0
        else:
            since += 1
            if since >= patience:
                break
        bar.set_postfix(loss=f"{value:.4g}")
    return RefineResult(vertices=best_verts, history=history, iterations=it + 1, converged=since >= patience,
                        used_depth=has_depth)


def _as_landmarks(matches, template: Template) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(corners (M, 3), barycentrics (M, 3), world points (1, M, 3)) of the matches with depth."""
    ok = matches.has_depth
    return (template.faces[torch.as_tensor(matches.faces[ok], dtype=torch.long)],
            torch.as_tensor(matches.bary[ok], dtype=torch.float32),
            torch.as_tensor(matches.points[ok], dtype=torch.float32)[None])


def _scaled_camera(camera, factor: int):
    """The camera of images downsampled by ``factor`` (pixel centres stay at integers)."""
    from sft.camera import Camera

    k = camera.intrinsics.clone()
    k[:, :2, :2] /= factor
    k[:, :2, 2] = (k[:, :2, 2] + 0.5) / factor - 0.5
    return Camera(k, camera.world_to_camera, width=camera.width // factor, height=camera.height // factor)


def _images(obs: Observation, factor: int) -> dict[str, torch.Tensor]:
    """Observation images (1, C, H/f, W/f): masked means of the valid pixels in each f x f block."""
    import torch.nn.functional as F

    rgb, depth, normals, mask = obs.rgb[None], obs.depth[None], obs.normals[None], obs.mask[None]
    if factor == 1:
        return {"rgb": rgb, "depth": depth, "normals": normals, "mask": mask}
    h, w = (obs.height // factor) * factor, (obs.width // factor) * factor
    crop = lambda x: x[..., :h, :w].to(torch.float32)  # noqa: E731
    m = crop(mask)
    valid = crop((depth > 0) & mask)
    pool = lambda x: F.avg_pool2d(x, factor)  # noqa: E731
    count = pool(valid).clamp(min=1e-6)
    normals_c = pool(crop(normals) * valid)
    return {
        "rgb": pool(crop(rgb)),
        "depth": pool(crop(depth) * valid) / count * (pool(valid) > 0.5),
        "normals": normals_c / normals_c.norm(dim=1, keepdim=True).clamp(min=1e-6),
        "mask": pool(m) > 0.5,
    }
