"""Shape refinement by differentiable rendering (the `optimize` method; `hybrid` builds on it)."""

from sft.refine.losses import DEFAULT_WEIGHTS, WIDE_WEIGHTS, PAPER_WEIGHTS, LossWeights, refinement_losses
from sft.refine.refine import RefineResult, refine
from sft.refine.starts import best_start

__all__ = ["DEFAULT_WEIGHTS", "WIDE_WEIGHTS", "PAPER_WEIGHTS", "LossWeights", "RefineResult", "best_start", "refine", "refinement_losses"]
