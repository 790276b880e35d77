"""Shape refinement by differentiable rendering (the `optimize` method; `hybrid` builds on it), and
the Gauss-Newton refinement of a tracked frame (:mod:`sft.refine.gauss_newton`)."""

from sft.refine.gauss_newton import GaussNewtonResult, GaussNewtonSettings, gauss_newton
from sft.refine.losses import DEFAULT_WEIGHTS, PAPER_WEIGHTS, TERMS, WIDE_WEIGHTS, LossTerm, LossWeights, refinement_losses
from sft.refine.refine import RefineResult, RefineSettings, RefineStep, refine, refine_batch, refine_steps

__all__ = ["GaussNewtonResult", "GaussNewtonSettings", "gauss_newton", "DEFAULT_WEIGHTS", "WIDE_WEIGHTS", "PAPER_WEIGHTS", "TERMS", "LossTerm", "LossWeights", "RefineResult",
           "RefineSettings", "RefineStep", "refine", "refine_batch", "refine_steps", "refinement_losses"]
