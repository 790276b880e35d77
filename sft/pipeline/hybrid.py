"""The ``hybrid`` method: DeformNet's prediction refined by differentiable rendering (report
section 3), with texture-match landmarks and, where the matches disagree with the network, other
starts chosen by a short refinement.

The phases: the network's start (the rigid placement when no network fits the template), the
texture matches and how many agree with that start, the other starts and the choice among them
(:func:`sft.pipeline.starts.best_start`), and the final refinement.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from sft.classical.arap import estimate_arap_icp
from sft.classical.folds import fold_candidates, landmark_inliers
from sft.classical.matching import MatchSettings, texture_matches
from sft.classical.rigid import estimate_rigid_icp, estimate_template
from sft.classical.settings import ArapSettings
from sft.errors import InputError
from sft.family import grid_relabellings
from sft.learned.dense import DenseSettings, default_dense_model, dense_matches, dense_model_for
from sft.learned.predict import DeformNetSettings, estimate_deformnet
from sft.observation import Observation
from sft.pipeline.starts import StartSearch, best_start
from sft.refine.refine import RefineSettings, refine
from sft.result import FitResult
from sft.settings import Settings, check_bool, check_choice, check_int, check_range
from sft.template import Template

__all__ = ["HybridSettings", "SPEED_PRESETS", "STARTS", "estimate_hybrid"]

STARTS = ("auto", "all", "network")

# ``sft fit --speed``: the changes each preset makes to the defaults (L-BFGS in the smoothing metric,
# 26 iterations, 700 observed points in the Chamfer term, texture matches on the image enlarged
# twice, short runs of 25 in the start search). ``'fast'``: 10 iterations with the flow term
# recomputed every 5, 4 splat samples per face (subdivision 2) instead of 9, 400 observed points,
# short runs of 10, no dense start. ``'accurate'`` is an earlier default: Adam's 200 steps on the vertices
# themselves, 1,500 observed points, the image enlarged three times for the matches, 60 iterations
# in the start search.
SPEED_PRESETS = {
    "fast": {"refine.iterations": 10, "refine.flow_every": 5, "refine.splat.subdivision": 2, "refine.max_points": 400,
             "search.iterations": 10, "dense_start": False},
    "default": {},
    "accurate": {"refine.optimizer": "adam", "refine.precondition": 0.0, "refine.iterations": 200, "refine.flow_every": 40,
                 "refine.max_points": 1500, "matching.upscale": 3, "search.iterations": 60},
}


@dataclass(frozen=True)
class HybridSettings(Settings):
    """Settings of ``hybrid``.

    Attributes:
        network: the DeformNet checkpoint (the shipped one by default).
        refine: the final refinement's settings (26 L-BFGS iterations in the smoothing metric
            ``precondition=0.5``, the ``'wide'`` weights with the flow term recomputed every 10
            iterations and both wide-reach terms faded out by 60% of the run, 700 observed points
            in the Chamfer term). The short runs of the start search use them too, without the fade.
        landmarks: tie the refinement to the texture matches
            (:func:`sft.classical.matching.texture_matches`, the ``landmarks`` term); they say which
            part of the cloth is where, which the pixel and Chamfer terms cannot.
        matching: the texture matches' settings (:class:`~sft.classical.matching.MatchSettings`;
            the observed image enlarged twice before SIFT looks at it).
        starts: ``'auto'``: when fewer than ``agreement`` of the matches agree (within 5% of the
            shorter side) with the network's prediction, also try the starts of
            :func:`sft.classical.folds.fold_candidates` (the texture turned round, flat folds from
            the matches and the silhouette) and refine the best; ``'all'``: always; ``'network'``: never.
        agreement: the share of matches that must agree with the network's start in ``'auto'``.
        search: the start search's settings (:class:`~sft.pipeline.starts.StartSearch`).
        iterations_after_starts: the final refinement's cap when the other starts were tried
            (None: 1.5 x ``refine.iterations``); those are the fits far from the network's start.
        classical_start: also try the ``arap-icp`` estimate (:func:`sft.classical.arap.estimate_arap_icp`,
            from the same texture matches) as a start: ``True`` wherever the other starts are
            tried; ``'auto'`` where the network's start is weak: no network made for this template
            (the family model or the rigid placement starts) or fewer than ``min_matches`` texture
            matches to check the start against (a plain cloth, depth only); there the network's
            start and the ``arap-icp`` estimate compete in the start search even when ``starts``
            would not try others; ``False``: never.
        min_matches: see ``classical_start``.
        dense_start: also try the start made from the dense correspondences
            (:func:`sft.learned.dense.dense_matches`: hundreds of pixels, each tied to the template
            point the network places there, on any grid cloth, with or without texture), fitted by
            ``arap-icp`` with ``dense_arap``'s settings: ``True``: on every grid template, and the
            start search then always runs; ``'auto'``: on a grid template where the start search
            runs for the other starts (the network's start disagrees with the texture matches, or
            is weak); ``False``: never. Its labelling: as it comes where the dense model can tell
            it (a cloth whose texture keeps its rectangle's symmetries, such as a plain one; or a
            model fine-tuned on this cloth); elsewhere the one most texture matches agree with,
            and with fewer than ``min_matches`` of them every labelling competes (four starts, or
            eight).
        dense: the dense network's settings (:class:`~sft.learned.dense.DenseSettings`).
        dense_arap: the ``arap-icp`` settings of the dense start: the correspondences are trusted
            (no gate, a strong weight), since a dense network's errors are small and many.
        dense_landmarks: where the dense start wins in its own labelling and fewer than
            ``min_matches`` texture matches have depth, the final refinement takes the dense
            correspondences as its landmarks.
    """

    network: DeformNetSettings = DeformNetSettings()
    refine: RefineSettings = RefineSettings(optimizer="lbfgs", iterations=26, weights="wide", flow_every=10,
                                            wide_until=0.6, precondition=0.5, max_points=700)
    landmarks: bool = True
    matching: MatchSettings = MatchSettings(upscale=2)
    starts: str = "auto"
    agreement: float = 0.6
    search: StartSearch = StartSearch(iterations=25)
    iterations_after_starts: int | None = None
    classical_start: bool | str = "auto"
    min_matches: int = 10
    dense_start: bool | str = "auto"
    dense: DenseSettings = DenseSettings()
    dense_arap: ArapSettings = ArapSettings(landmark_gate=100.0, w_land=10.0, iterations=20)
    dense_landmarks: bool = False

    def _check(self) -> None:
        if not isinstance(self.matching, MatchSettings):
            raise InputError(f"matching must be a MatchSettings, got {type(self.matching).__name__}")
        if self.classical_start not in (True, False, "auto"):
            raise InputError(f"classical_start must be true, false or 'auto', got {self.classical_start!r}")
        check_int("min_matches", self.min_matches, minimum=0)
        if self.dense_start not in (True, False, "auto"):
            raise InputError(f"dense_start must be true, false or 'auto', got {self.dense_start!r}")
        check_bool("dense_landmarks", self.dense_landmarks)
        check_choice("starts", self.starts, STARTS)
        check_range("agreement", self.agreement, 0.0, 1.0)
        check_bool("landmarks", self.landmarks)
        n = self.iterations_after_starts
        if n is not None and not (isinstance(n, int) and not isinstance(n, bool) and n >= 1):
            raise InputError(f"iterations_after_starts must be an integer >= 1 or null, got {n!r}")


def _network_start(obs: Observation, template: Template, settings: HybridSettings) -> tuple[FitResult, str, str]:
    """``(start, its name, how the message names it)``: DeformNet's prediction, or the rigid
    placement (``optimize``'s start) when no network fits this template or image size."""
    start = estimate_deformnet(obs, template, settings.network)
    if start:
        if start.info.get("network") == "family":
            return start, "family-network", "the family DeformNet"
        return start, "network", "DeformNet"
    fallback = estimate_rigid_icp(obs, template)
    fallback = fallback if fallback else estimate_template(obs, template)
    return fallback, fallback.method, f"{fallback.method} (DeformNet unavailable: {start.message})"


def _other_starts(obs: Observation, template: Template, settings: HybridSettings, first: str, init, matches,
                  *, folds: bool, classical: bool) -> list:
    """``[(name, (V, 3) vertices)]``: the default start, the fold candidates (with ``folds``) and
    (with ``classical``) the ``arap-icp`` estimate."""
    candidates = [(first, init)] + (fold_candidates(obs, template, init, matches) if folds else [])
    if classical:
        arap = estimate_arap_icp(obs, template, matches=matches)
        candidates += [("arap-icp", arap.vertices)] if arap else []
    return candidates


def _dense_model(template: Template, settings: HybridSettings):
    """The dense model ``settings.dense`` names (the shipped one for ``template`` by default).

    Raises:
        InputError: none fits the template (not a grid, another cloth or family, no weights).
    """
    ckpt = settings.dense.checkpoint
    return dense_model_for(template, ckpt) if ckpt is not None else default_dense_model(template)[0]


def _shape_relabellings(template: Template) -> np.ndarray:
    """(S, V) the relabellings of the template's grid that keep its rectangle
    (:func:`sft.family.grid_relabellings`: 8 for a square grid of equal sides, else 4)."""
    w, h = template.size
    ny, nx = template.grid_shape
    return grid_relabellings(ny, nx, square=nx == ny and abs(w - h) <= 1e-6 * max(w, h))


def _every_labelling_looks_alike(template: Template) -> bool:
    """Whether the cloth's texture keeps every symmetry of its rectangle (a plain cloth): then any
    labelling of a fit is as right as another."""
    return len(template.symmetries()) == len(_shape_relabellings(template))


def _dense_starts(obs: Observation, template: Template, settings: HybridSettings, matches) -> tuple[list, dict, object]:
    """``([(name, (V, 3) vertices)], info, the dense matches or None)``: the ``arap-icp`` fit to the
    dense correspondences, in the labelling the texture matches prefer (every labelling when they
    cannot tell); no start where the template is not a grid the dense model covers, or too few
    correspondences have depth."""
    try:
        model = _dense_model(template, settings)
    except InputError as exc:
        return [], {"dense": f"not used: {exc}"}, None
    found = dense_matches(model, obs, template, count=settings.dense.count, max_error=settings.dense.max_error,
                          mirror=settings.dense.mirror)
    n = int(found.has_depth.sum())
    info = {"dense_matches": n}
    if n < 3 * settings.min_matches:
        return [], {**info, "dense": f"not used: {n} dense correspondences with depth"}, None
    verts = estimate_arap_icp(obs, template, settings.dense_arap, matches=found).vertices
    if model.config.template or _every_labelling_looks_alike(template):  # its labelling is right as it is
        return [("dense", verts)], info, found
    options = [verts[torch.from_numpy(p)] for p in _shape_relabellings(template)]
    if matches is not None and int(matches.has_depth.sum()) >= settings.min_matches:
        agree = [landmark_inliers(v, matches, template, 0.05 * template.shorter_side) for v in options]
        k = int(np.argmax(agree))
        return [(f"dense-{k}", options[k])], {**info, "dense_labelling_agreement": agree}, found
    return [(f"dense-{k}", v) for k, v in enumerate(options)], info, found


def estimate_hybrid(obs: Observation, template: Template, settings: HybridSettings | None = None) -> FitResult:
    """DeformNet initialisation, then :func:`sft.refine.refine` (see :class:`HybridSettings`).
    Without a network for this template it starts from the rigid placement, as ``optimize`` does,
    and says so in its message.

    A depth-only observation (``obs.has_rgb`` False) runs without colour: DeformNet predicts from
    depth and normals (:func:`sft.learned.predict.predict` says how), there are no texture matches
    (so no landmarks and no fold starts; with ``classical_start='auto'`` the ``arap-icp`` estimate
    competes with the network's start), and the refinement's colour terms are off; the message
    says so."""
    settings = HybridSettings() if settings is None else settings
    start, first, note = _network_start(obs, template, settings)
    init, info = start.vertices, {"start": first}
    final = settings.refine
    matches = None
    if settings.landmarks:
        matches = texture_matches(obs, template, settings.matching)
        with_depth = int(matches.has_depth.sum())
        agree = landmark_inliers(init, matches, template, 0.05 * template.shorter_side)
        info.update(matches=with_depth, matches_agreeing=agree)
        folds = settings.starts == "all" or (settings.starts == "auto" and agree < settings.agreement * with_depth)
        weak = first != "network" or with_depth < settings.min_matches
        classical = settings.classical_start is True or (settings.classical_start == "auto" and weak)
        search = folds or (classical and settings.classical_start == "auto" and settings.starts != "network")
        want = settings.dense_start is True or (settings.dense_start == "auto" and search and template.grid_shape is not None)
        dense, dense_info, found = _dense_starts(obs, template, settings, matches) if want else ([], {}, None)
        info.update(dense_info)
        if search or dense:
            candidates = _other_starts(obs, template, settings, first, init, matches, folds=folds, classical=classical)
            candidates += dense
            k, _, short = best_start(obs, template, [v for _, v in candidates], refine_settings=settings.refine,
                                     search=settings.search, matches=matches)
            init = candidates[k][1]
            after = settings.iterations_after_starts
            final = final.replace(iterations=final.iterations * 3 // 2 if after is None else after)
            info.update(start=candidates[k][0], starts_tried=len(candidates),
                        short_scores={candidates[a][0]: b for a, b in short.items()})
            if k:
                why = ("the dense correspondences' start fitted best" if candidates[k][0].startswith("dense") else
                       f"only {agree} of {with_depth} texture matches agreed" if folds else
                       f"the network's start was weak ({with_depth} texture matches)" if first == "network" else
                       "the family network is made for no one template, so its start is checked"
                       if first == "family-network" else "no network made for this template")
                note = f"{note} (start {candidates[k][0]} of {len(candidates)}: {why})"
            if settings.dense_landmarks and candidates[k][0] == "dense" and with_depth < settings.min_matches:
                matches = found  # the start's own labelling
                info.update(landmarks="dense")
    result = refine(obs, template, init, final, matches=matches)
    last = result.history[-1] if result.history else {}
    colour = "" if obs.has_rgb else "; depth only: no colour terms, no texture matches"
    return FitResult(vertices=result.vertices, method="hybrid",
                     message=f"{result.iterations} refinement iterations from {note}, final loss "
                             f"{last.get('total', float('nan')):.4g}{colour}",
                     info={"history": result.history, "iterations": result.iterations,
                           "evaluations": result.evaluations, "converged": result.converged,
                           "used_depth": result.used_depth, **info})
