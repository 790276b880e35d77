"""Choosing among several starts for :func:`sft.refine.refine`.

Refinement is local: started on the wrong side of a fold, or with the texture turned the wrong way
round, it settles on a shape that fills the silhouette and matches the depth but puts the wrong part
of the cloth there. :func:`best_start` runs the same objective briefly from each start and keeps the
one that ends lowest.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from sft.errors import InputError
from sft.observation import Observation
from sft.refine.losses import term_names
from sft.refine.refine import RefineSettings, refine, refine_batch
from sft.settings import Settings, check_bool, check_int, check_positive
from sft.template import Template

__all__ = ["StartSearch", "best_start", "start_score"]


@dataclass(frozen=True)
class StartSearch(Settings):
    """Settings of :func:`best_start`.

    Attributes:
        keep: starts refined: the first (the default one) and the ``keep - 1`` others that score
            lowest on their own shape.
        iterations: steps of each short refinement (no early stop, so all end on the same schedule).
        texture_weight: the score weights the RGB term at least this much: starts that differ in
            which way round the texture lies (same surface, same depth) differ in little else.
        left_out: terms left out of the score. The flow term ties each start to what its own
            render finds, so a wrong start whose flow finds little to agree on would score low on it.
        half_resolution: score and refine every start on the half-resolution images (the
            refinement's coarse level): faster, and coarser.
        batch: score the starts (``keep`` at a time), and run the short refinements, as one batch
            (:func:`~sft.refine.refine.refine_batch`: one render of every start per evaluation,
            each start with its own optimiser state); False: one start after another, the same
            choice at more cost.
    """

    keep: int = 6
    iterations: int = 60
    texture_weight: float = 1.0
    left_out: tuple[str, ...] = ("flow",)
    half_resolution: bool = False
    batch: bool = True

    def _check(self) -> None:
        check_int("search.keep", self.keep, minimum=1)
        check_int("search.iterations", self.iterations, minimum=1)
        check_positive("search.texture_weight", self.texture_weight, allow_zero=True)
        unknown = [t for t in self.left_out if t not in term_names()]
        if unknown:
            raise InputError(f"search.left_out: unknown term(s) {unknown}; terms: {', '.join(term_names())}")
        check_bool("search.half_resolution", self.half_resolution)
        check_bool("search.batch", self.batch)


def start_score(step: dict, refine_settings: RefineSettings, search: StartSearch) -> float:
    """The score of one history entry of :func:`refine`: its total without the ``left_out`` terms,
    with the RGB term raised to at least ``texture_weight``."""
    weights = refine_settings.loss_weights.to_dict()
    total = step["total"]
    for name in search.left_out:
        total = total - weights[name] * step[name]
    return total + max(0.0, search.texture_weight - weights["rgb"]) * step["rgb"]


def best_start(obs: Observation, template: Template, starts: Sequence[torch.Tensor], *,
               refine_settings: RefineSettings = RefineSettings(), search: StartSearch = StartSearch(),
               matches=None) -> tuple[int, list[float], dict[int, float]]:
    """Index of the start (each (V, 3)) whose short refinement reaches the lowest score
    (:func:`start_score`).

    Every start is scored on its own shape (one render); the first start (the default one) and the
    ``search.keep - 1`` lowest of the others are refined for ``search.iterations`` steps with
    ``refine_settings`` (without early stop and without the fade of the ``'fade'`` terms), and the
    lowest final score wins.

    Returns:
        ``(index, initial_scores, short_scores)``: the winner, every start's initial score, and the
        final score of each start refined (by index).

    Raises:
        InputError: no start.
    """
    if len(starts) == 0:
        raise InputError("best_start needs at least one start, got none")
    if len(starts) == 1:
        return 0, [], {}
    short_settings = refine_settings.replace(iterations=search.iterations, patience=10**9, wide_until=1.0,
                                             coarse_fraction=1.0 if search.half_resolution else 0.0)
    # The first step's score comes before any update, so the terms it leaves out need not be
    # computed when they are the flow term (a render and two optical flows per start).
    # One Adam iteration records the objective at the start before its update, whatever the optimiser.
    first_settings = short_settings.replace(iterations=1, optimizer="adam", precondition=0.0,
                                            flow_every=0 if "flow" in search.left_out else short_settings.flow_every)
    # At most ``keep`` starts in one batch: a batch's renders and their autograd graphs are held at once.
    batch = search.keep if search.batch else 0
    initial = [start_score(r.history[0], short_settings, search)
               for r in _refine_each(obs, template, starts, first_settings, matches, batch)]
    chosen = [0] + [int(k) for k in np.argsort(initial[1:], kind="stable")[: search.keep - 1] + 1]
    results = _refine_each(obs, template, [starts[k] for k in chosen], short_settings, matches, batch)
    short = {k: start_score(r.history[-1], short_settings, search) for k, r in zip(chosen, results)}
    return min(short, key=short.get), initial, short


def _refine_each(obs: Observation, template: Template, starts: Sequence[torch.Tensor], settings: RefineSettings,
                 matches, batch: int) -> list:
    """:func:`refine` of each start: in batches of at most ``batch`` starts (0: one after another)."""
    if batch:
        return [r for k in range(0, len(starts), batch)
                for r in refine_batch(obs, template, starts[k:k + batch], settings, matches=matches)]
    return [refine(obs, template, s, settings, matches=matches) for s in starts]
