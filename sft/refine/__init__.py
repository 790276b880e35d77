"""Shape refinement by differentiable rendering (the `optimize` method; `hybrid` builds on it)."""

from sft.refine.losses import DEFAULT_WEIGHTS, WIDE_WEIGHTS, PAPER_WEIGHTS, LossWeights, refinement_losses
from sft.refine.refine import RefineResult, refine

__all__ = ["DEFAULT_WEIGHTS", "WIDE_WEIGHTS", "PAPER_WEIGHTS", "LossWeights", "RefineResult", "refine", "refinement_losses"]
