"""Choosing among several starts for :func:`sft.refine.refine`.

Refinement is local: started on the wrong side of a fold, or with the texture turned the wrong way
round, it settles on a shape that fills the silhouette and matches the depth but puts the wrong part
of the cloth there. :func:`best_start` runs the same objective briefly from each start and keeps the
one that ends lowest.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from sft.observation import Observation
from sft.template import Template

__all__ = ["best_start"]


def best_start(obs: Observation, template: Template, starts: Sequence[torch.Tensor], *, keep: int = 6,
               iterations: int = 60, texture_weight: float = 1.0, half_resolution: bool = False,
               **refine_options) -> tuple[int, list[float], dict[int, float]]:
    """Index of the start (each (V, 3)) whose short refinement reaches the lowest score.

    The score is the refinement loss with the RGB term weighted at least ``texture_weight``: starts
    that differ in which way round the texture lies (same surface, same depth) differ in little
    else. Every start is scored on its own shape (one render); the first start (the default one)
    and the ``keep - 1`` lowest of the others are refined for ``iterations`` steps (no early stop,
    so all end on the same schedule), and the lowest final score wins. On the 30 of the first 50
    `folds` test samples where `hybrid` tries its other starts, weighting RGB at 1 rather than the
    refinement's 0.2 and refining 6 rather than 4 starts lowered the mean error of the chosen short
    run from 0.45 to 0.36 (``docs/model.md``). ``half_resolution``: score and refine every start on
    the half-resolution images (``refine``'s coarse level): on the first 50 `folds` samples 15.3 s
    per `hybrid` fit against about 17 s, the same choices but one (a sample no start was near).

    Returns:
        ``(index, initial_scores, short_scores)``: the winner, every start's initial score, and the
        final score of each start refined (by index).
    """
    from sft.refine.refine import refine, resolve_weights

    if len(starts) == 0:
        raise ValueError("best_start needs at least one start, got none")
    if keep < 1 or iterations < 1:
        raise ValueError(f"keep and iterations must be >= 1, got keep={keep}, iterations={iterations}")
    if len(starts) == 1:
        return 0, [], {}
    # No fade of the wide-reach terms in the short runs (`wide_until`): the score below takes the
    # flow term's full weight back out of the total.
    options = {k: v for k, v in refine_options.items()
               if k not in ("iterations", "patience", "progress", "coarse_fraction", "wide_until")}
    if half_resolution:
        options["coarse_fraction"] = 1.0  # every step on the half-resolution images
    weights = resolve_weights(options.get("weights", "default"))
    extra = max(0.0, texture_weight - weights.rgb)

    def score(step: dict) -> float:
        # The flow term is left out: it ties each start to what its own render finds, so a wrong
        # start whose flow finds little to agree on would score low on it.
        return step["total"] - weights.flow * step["flow"] + extra * step["rgb"]

    # The first step's score comes before any update, so the flow term it leaves out need not be
    # computed (a render and two optical flows per start).
    first = {**options, "flow_every": 0}
    initial = [score(refine(obs, template, s, iterations=1, **first).history[0]) for s in starts]
    chosen = [0] + [int(k) for k in np.argsort(initial[1:], kind="stable")[: keep - 1] + 1]
    short = {}
    for k in chosen:
        result = refine(obs, template, starts[k], iterations=iterations, patience=10**9, **options)
        short[k] = score(result.history[-1])
    return min(short, key=short.get), initial, short
