"""Shape refinement by differentiable rendering (the `optimize` method; `hybrid` builds on it)."""

from sft.refine.losses import DEFAULT_WEIGHTS, PAPER_WEIGHTS, TERMS, WIDE_WEIGHTS, LossTerm, LossWeights, refinement_losses
from sft.refine.refine import RefineResult, RefineSettings, RefineStep, refine, refine_batch, refine_steps

__all__ = ["DEFAULT_WEIGHTS", "WIDE_WEIGHTS", "PAPER_WEIGHTS", "TERMS", "LossTerm", "LossWeights", "RefineResult",
           "RefineSettings", "RefineStep", "refine", "refine_batch", "refine_steps", "refinement_losses"]
