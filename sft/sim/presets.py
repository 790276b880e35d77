"""Named recipes of grasps: how many, which vertex, which trajectory, and its ranges.

Every length is for the report's cloth (shorter side 4) and is multiplied by
``template.shorter_side / 4`` when a sample is drawn; speeds likewise, and times are in seconds.

``paper``
    The report's recipe (section 4.1): one grasp of a uniformly random vertex, half the time random
    steps and half the time a Bezier move to a cloth vertex at planar distance [1, 3.5] through a
    middle high point lifted by [0.1, 0.3]. Such low lifts mostly drag, turn and wrinkle the cloth;
    only some samples fold. On 200 samples of the 4 x 6 cloth: 32% rise above 0.1 x the shorter
    side, 26% have overlapping layers (over 1% of the triangles above another part of the cloth),
    9% have over 1% of their triangles flipped.
``folds``
    Harder states: one to three grasps in a row, mostly of boundary vertices, mostly Bezier moves
    lifted by [0.6, 1.5], so that flaps flip over and layers overlap: about 80% rise above 0.1 x
    the shorter side, about 90% have overlapping layers (median 13% of the triangles over another
    layer), 75% have flipped flaps. About 3% of first draws pass through themselves somewhere and are
    drawn again (see :func:`sft.sim.simulate_sample`); ``paper`` had none in 200.
"""

from __future__ import annotations

from sft.errors import InputError

import dataclasses
from dataclasses import dataclass, field

__all__ = ["Preset", "PRESETS", "get_preset"]


@dataclass(frozen=True)
class Preset:
    """A recipe of grasps.

    Attributes
    ----------
    name : str
    grasps : (int, int)
        Inclusive range of the number of grasps in a row.
    kinds : dict
        Probability of each trajectory kind, ``{'bezier': p, 'random': 1 - p}``.
    boundary : float
        Probability that a grasp takes a boundary vertex; otherwise any vertex, uniformly.
    distance, lift, middle : (float, float)
        Bezier ranges: planar distance to the target, lift of the middle high point (the apex of
        the path), and its fraction of the way (see :func:`sft.sim.trajectories.bezier`).
    n_steps : (int, int)
        Inclusive range of the number of random steps.
    step, step_lift : (float, float)
        Random-step ranges: planar length of each step and height of its knots (the report gives
        none; these are ours).
    speed : float
        Mean gripper speed (units per second): the moves take 0.5-2 s.
    hold : float
        Seconds the gripper holds still at the end of a move before it opens.
    between_speed : float
        Before another grasp the cloth settles to this speed (see ``ClothScene.settle``) ...
    between_steps : int
        ... or for at most this many steps.
    """

    name: str
    grasps: tuple[int, int] = (1, 1)
    kinds: dict = field(default_factory=lambda: {"bezier": 0.5, "random": 0.5})
    boundary: float = 0.0
    distance: tuple[float, float] = (1.0, 3.5)
    lift: tuple[float, float] = (0.1, 0.3)
    middle: tuple[float, float] = (0.3, 0.7)
    n_steps: tuple[int, int] = (2, 5)
    step: tuple[float, float] = (0.3, 1.0)
    step_lift: tuple[float, float] = (0.1, 0.3)
    speed: float = 2.0
    hold: float = 0.15
    between_speed: float = 0.2
    between_steps: int = 60

    def __post_init__(self) -> None:
        lo, hi = self.grasps
        if not (isinstance(lo, int) and isinstance(hi, int) and 1 <= lo <= hi):
            raise ValueError(f"Preset.grasps must be integers 1 <= min <= max, got {self.grasps!r}")
        if not self.kinds or any(k not in ("bezier", "random") for k in self.kinds):
            raise ValueError(f"Preset.kinds must map 'bezier' and/or 'random' to probabilities, got {self.kinds!r}")
        if any(p < 0 for p in self.kinds.values()) or abs(sum(self.kinds.values()) - 1.0) > 1e-9:
            raise ValueError(f"Preset.kinds probabilities must be >= 0 and sum to 1, got {self.kinds!r}")
        if not 0.0 <= self.boundary <= 1.0:
            raise ValueError(f"Preset.boundary must lie in [0, 1], got {self.boundary!r}")
        for name in ("distance", "lift", "middle", "step", "step_lift"):
            lo, hi = getattr(self, name)
            if not (0.0 <= lo <= hi) or (name == "middle" and hi > 1.0):
                raise ValueError(f"Preset.{name} must be a range 0 <= min <= max, got {getattr(self, name)!r}")
        lo, hi = self.n_steps
        if not (isinstance(lo, int) and isinstance(hi, int) and 1 <= lo <= hi):
            raise ValueError(f"Preset.n_steps must be integers 1 <= min <= max, got {self.n_steps!r}")
        if not (self.speed > 0 and self.hold >= 0 and self.between_speed > 0 and self.between_steps >= 0):
            raise ValueError("Preset.speed and between_speed must be positive, hold and between_steps >= 0")

    def to_dict(self) -> dict:
        """The preset as a JSON-serialisable dict."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()}


PRESETS: dict[str, Preset] = {
    "paper": Preset(name="paper"),
    "folds": Preset(
        name="folds",
        grasps=(1, 3),
        kinds={"bezier": 0.8, "random": 0.2},
        boundary=0.8,
        lift=(0.6, 1.5),
        n_steps=(2, 3),
        step_lift=(0.5, 1.5),
        speed=3.0,
        hold=0.1,
        between_speed=0.5,
        between_steps=40,
    ),
}


def get_preset(preset: str | Preset) -> Preset:
    """The preset named ``preset`` (or ``preset`` itself when it already is one).

    Raises
    ------
    ValueError
        Unknown name; the message lists the presets.
    """
    if isinstance(preset, Preset):
        return preset
    if not isinstance(preset, str):
        raise TypeError(f"preset must be a preset name or a Preset, got {type(preset).__name__}")
    try:
        return PRESETS[preset]
    except KeyError:
        raise InputError(f"unknown preset {preset!r}; available presets: {', '.join(sorted(PRESETS))}") from None
