"""The ``hybrid`` method: DeformNet's prediction refined by differentiable rendering (report
section 3), with texture-match landmarks and, where the matches disagree with the network, other
starts chosen by a short refinement."""

from __future__ import annotations

import os

from sft.classical.arap import estimate_arap_icp
from sft.classical.folds import fold_candidates, landmark_inliers
from sft.classical.matching import texture_matches
from sft.classical.rigid import estimate_rigid_icp, estimate_template
from sft.learned.predict import estimate_deformnet
from sft.observation import Observation
from sft.pipeline.starts import best_start
from sft.refine.refine import refine
from sft.result import FitResult
from sft.template import Template

__all__ = ["estimate_hybrid"]

_HYBRID_STARTS = ("auto", "all", "network")


def estimate_hybrid(obs: Observation, template: Template, *, checkpoint: str | os.PathLike | None = None,
                    iterations: int = 200, weights: str = "wide", landmarks: bool = True, starts: str = "auto",
                    flow_every: int = 40, wide_until: float = 0.6, short_half_resolution: bool = False,
                    iterations_after_starts: int | None = None, classical_start: bool = False, **options) -> FitResult:
    """DeformNet initialisation, then :func:`sft.refine.refine`. Without a network for this template
    (the shipped one is for the default 4 x 6 grid at 128 x 128) it starts from the rigid placement,
    as ``optimize`` does, and says so in its message.

    Args:
        iterations: the refinement's cap (200; the landmark term removed most of the early plateau
            stops, and 300 took 13 s per `paper` observation against the 10 s budget).
        landmarks: tie the refinement to the texture matches (:func:`sft.classical.matching.texture_matches`,
            the ``landmarks`` loss term); they say which part of the cloth is where, which the
            pixel and Chamfer terms cannot.
        starts: ``'auto'``: when fewer than 60% of the matches agree (within 5% of the shorter side)
            with the network's prediction, also try the starts of :func:`sft.classical.folds.fold_candidates`
            (the texture turned round, flat folds from the matches and the silhouette) and refine
            the best (:func:`sft.pipeline.starts.best_start`); ``'all'``: always; ``'network'``: never.
        weights: the refinement's loss weights (:func:`sft.refine.refine`): ``'wide'``, the
            default ones plus the window-averaged colour term and the optical-flow correspondences
            (``'default'``: without them, as before).
        flow_every: how often (iterations) the flow correspondences are recomputed; 0: none.
        wide_until: the final refinement fades those two terms out by this share of its steps, so
            that it ends on the default terms' fit; the short runs that choose the start keep them
            throughout. On the first 50 `folds` samples: 0.199 (median 0.070), against 0.213 with
            the default weights and 0.209 without the fade (``docs/model.md``).
        short_half_resolution: run :func:`sft.pipeline.starts.best_start`'s short refinements at half
            resolution (faster, off by default: ``docs/model.md``).
        iterations_after_starts: the final refinement's cap when the other starts were tried (None:
            1.5 x ``iterations``, 300 by default); those are the fits far from the network's
            start. 300 against 200 on the first 50 `folds` samples: the 30 that tried them 0.294
            -> 0.286 (19 better by over 0.005, 3 worse), about 3 s more each; `paper` tries them on
            2% of its samples.
        classical_start: where the other starts are tried, also try the ``arap-icp`` estimate
            (:func:`sft.classical.arap.estimate_arap_icp`, from the same texture matches; about 3 s).
            Off by default, not yet measured beyond the first 50 `folds` samples: 0.1026 against
            0.1114 (6 better by over 0.01, 2 worse; ``docs/model.md``).
    """

    if starts not in _HYBRID_STARTS:
        raise ValueError(f"starts must be one of {_HYBRID_STARTS}, got {starts!r}")
    if iterations_after_starts is not None and not (isinstance(iterations_after_starts, int) and iterations_after_starts >= 1):
        raise ValueError(f"iterations_after_starts must be an integer >= 1 or None, got {iterations_after_starts!r}")
    start = estimate_deformnet(obs, template, checkpoint=checkpoint)
    note, first = "DeformNet", "network"  # how the message and the start table name the default start
    if not start:
        # No network for this template (or image size): refine from the rigid placement instead,
        # the `optimize` method's start, and say so.
        fallback = estimate_rigid_icp(obs, template)
        fallback = fallback if fallback else estimate_template(obs, template)
        note = f"{fallback.method} (DeformNet unavailable: {start.message})"
        start, first = fallback, fallback.method
    init, info = start.vertices, {"start": first}
    matches = None
    if landmarks:
        matches = texture_matches(obs, template)
        with_depth = int(matches.has_depth.sum())
        agree = landmark_inliers(init, matches, template, 0.05 * template.shorter_side)
        info.update(matches=with_depth, matches_agreeing=agree)
        if starts == "all" or (starts == "auto" and agree < 0.6 * with_depth):
            candidates = [(first, init)] + fold_candidates(obs, template, init, matches)
            if classical_start:
                arap = estimate_arap_icp(obs, template, matches=matches)
                candidates += [("arap-icp", arap.vertices)] if arap else []
            k, _, short = best_start(obs, template, [v for _, v in candidates], weights=weights, matches=matches,
                                     flow_every=flow_every, half_resolution=short_half_resolution, **options)
            init = candidates[k][1]
            iterations = iterations * 3 // 2 if iterations_after_starts is None else iterations_after_starts
            info.update(start=candidates[k][0], starts_tried=len(candidates),
                        short_scores={candidates[a][0]: b for a, b in short.items()})
            if k:
                note = f"{note} (start {candidates[k][0]} of {len(candidates)}: only {agree} of {with_depth} texture matches agreed)"
    result = refine(obs, template, init, iterations=iterations, weights=weights, matches=matches,
                    flow_every=flow_every, wide_until=wide_until, **options)
    last = result.history[-1] if result.history else {}
    return FitResult(vertices=result.vertices, method="hybrid",
                     message=f"{result.iterations} refinement iterations from {note}, final loss {last.get('total', float('nan')):.4g}",
                     info={"history": result.history, "iterations": result.iterations, "converged": result.converged,
                           "used_depth": result.used_depth, **info})
