"""DeformNet (report section 3.1): model, losses, training, checkpoints, and the ``deformnet`` and
``hybrid`` methods."""

from sft.learned.checkpoint import load_model, save_checkpoint
from sft.learned.losses import PAPER_DEFORM_WEIGHTS, DeformLossWeights, deformnet_losses
from sft.learned.model import DeformNet, DeformNetConfig, fourier_features

__all__ = ["DeformNet", "DeformNetConfig", "fourier_features", "DeformLossWeights", "PAPER_DEFORM_WEIGHTS",
           "deformnet_losses", "save_checkpoint", "load_model"]
