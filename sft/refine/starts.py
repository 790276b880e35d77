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


def best_start(obs: Observation, template: Template, starts: Sequence[torch.Tensor], *, keep: int = 4,
               iterations: int = 60, **refine_options) -> tuple[int, list[float], dict[int, float]]:
    """Index of the start (each (V, 3)) whose short refinement reaches the lowest loss.

    Every start is scored by the refinement loss of its own shape (one render); the ``keep`` lowest
    are refined for ``iterations`` steps (no early stop, so all end on the same schedule) and the
    lowest final loss wins.

    Returns:
        ``(index, initial_losses, short_losses)``: the winner, every start's initial loss, and the
        final loss of each start refined (by index).
    """
    from sft.refine.refine import refine

    if len(starts) == 0:
        raise ValueError("best_start needs at least one start, got none")
    if keep < 1 or iterations < 1:
        raise ValueError(f"keep and iterations must be >= 1, got keep={keep}, iterations={iterations}")
    if len(starts) == 1:
        return 0, [], {}
    options = {k: v for k, v in refine_options.items() if k not in ("iterations", "patience", "progress")}
    initial = [refine(obs, template, s, iterations=1, **options).history[0]["total"] for s in starts]
    short = {}
    for k in np.argsort(initial, kind="stable")[:keep]:
        result = refine(obs, template, starts[int(k)], iterations=iterations, patience=10**9, **options)
        short[int(k)] = result.history[-1]["total"]
    return min(short, key=short.get), initial, short
