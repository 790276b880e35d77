"""Cloth simulation (MuJoCo): a grid template as a flex on a table, grasped, moved, released, settled.

    >>> import numpy as np, sft
    >>> from sft.sim import simulate_sample
    >>> result = simulate_sample(sft.Template.grid(), np.random.default_rng(0), preset="paper")  # doctest: +SKIP
    >>> result.verts.shape, result.settled  # doctest: +SKIP
    ((651, 3), True)
"""

from sft.sim.checks import edge_stretch, flipped_fraction, self_intersections
from sft.sim.presets import PRESETS, Preset, get_preset
from sft.sim.sample import SimResult, simulate_sample
from sft.sim.scene import ClothScene
from sft.sim.settings import REFERENCE_SIDE, SimSettings
from sft.sim.trajectories import Trajectory, arc, bezier, drag, minimum_jerk, random_steps

__all__ = [
    "REFERENCE_SIDE",
    "ClothScene",
    "SimSettings",
    "Trajectory",
    "bezier",
    "random_steps",
    "minimum_jerk",
    "arc",
    "drag",
    "Preset",
    "PRESETS",
    "get_preset",
    "SimResult",
    "simulate_sample",
    "edge_stretch",
    "self_intersections",
    "flipped_fraction",
]
