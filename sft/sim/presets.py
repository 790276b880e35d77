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
``crumple``
    The three states a robot leaves a towel in. Each sample is one of three modes, drawn with
    ``modes`` (1/3 each):

    - ``drag``: a vertex (a boundary one with probability ``boundary``) is pulled along the table,
      lifted by ``drag_lift``, over ``drag_distance`` on a curve (``drag_bend``), heading away from
      the cloth's centre within ``drag_spread``: the cloth trails, wrinkles and bunches;
    - ``fold``: a corner (probability ``fold_corner``) or a point of an edge is lifted and laid on
      the cloth across from it (``fold_reach`` of the way to the opposite corner, or across to the
      opposite edge, turned by up to ``fold_spread``), through an arc lifted by ``fold_lift`` times
      its length at ``middle`` of the way (:func:`sft.sim.trajectories.arc`); then released;
    - ``drop``: the cloth hangs from a vertex (a boundary one with probability ``boundary``), its
      rest shape turned rigidly so that its centre lies below the vertex, tilted from the vertical by
      up to ``drop_tilt`` and turned about it at random, with its lowest point ``drop_height`` above
      the table (2-6, i.e. 0.5-1.5 shorter sides); the gripper holds it for ``hold`` seconds and
      opens, and the cloth falls through still air (``drop_drag``, see
      :meth:`sft.sim.ClothScene.fall`) and piles up.

    Every sample then settles fully (a drop's pile for up to twice ``max_settle_steps``, in steps
    no longer than ``timestep``: longer ones let a tall pile sink into the table).
    ``grasps``, ``kinds``, ``distance``, ``lift``, the random-step fields and ``between_*`` are not
    used. On 30 samples of the 4 x 6 cloth: 50% rise above 0.1 x the shorter side, 50% have
    overlapping layers, 60% have over 1% of their triangles flipped (drags 15%, 0%, 15%; folds
    56%, 78%, 89%; drops all three every time); 10% of first draws were drawn again. A sample takes
    about 1.3 s (drag), 4 s (fold) and 5.5 s (drop) on one core; the 0.3 x 0.3 cloth of 21 x 21
    vertices 0.8, 1.4 and 3 s.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

from sft.errors import InputError

__all__ = ["Preset", "PRESETS", "get_preset"]

_MODES = ("drag", "fold", "drop")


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
    modes : dict, optional
        Probability of each mode of a one-grasp sample, ``{'drag': p, 'fold': q, 'drop': 1 - p - q}``
        (see ``crumple`` in the module docstring). ``None`` (``paper``, ``folds``): grasps in a row as
        above, and the fields below are not used.
    drag_distance, drag_lift : (float, float)
        Ranges of a drag's planar length and of its height above the table.
    drag_bend : (float, float)
        Range of the sideways push of the drag's curve, a fraction of its length (see
        :func:`sft.sim.trajectories.drag`).
    drag_spread : float
        Largest angle (radians) between the drag and the direction from the cloth's centre to the
        grasped vertex.
    fold_corner : float
        Probability that a fold takes a corner; otherwise a vertex inside an edge.
    fold_reach : (float, float)
        Range of how far the fold lays the vertex: a fraction of the way to the opposite corner, or
        across the cloth to the opposite edge.
    fold_spread : float
        Largest turn (radians) of the fold's direction from the diagonal or the edge's normal.
    fold_lift : (float, float)
        Range of the fold arc's lift as a fraction of its planar length.
    drop_height : (float, float)
        Range of the height of the hanging cloth's lowest point above the table when it is let go.
    drop_tilt : float
        Largest tilt (radians) of the hanging cloth from the vertical.
    drop_drag : float
        Velocity damping rate (1/s) while the dropped cloth falls, still air: its terminal speed is
        ``gravity / drop_drag`` (about 2 units per second, half a shorter side, at 5). Faster
        landings push the bottom layer of the pile into the table.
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
    modes: dict | None = None
    drag_distance: tuple[float, float] = (1.5, 3.5)
    drag_lift: tuple[float, float] = (0.05, 0.3)
    drag_bend: tuple[float, float] = (0.2, 0.8)
    drag_spread: float = 0.75 * math.pi
    fold_corner: float = 0.5
    fold_reach: tuple[float, float] = (0.3, 1.0)
    fold_spread: float = math.pi / 8
    fold_lift: tuple[float, float] = (0.3, 0.6)
    drop_height: tuple[float, float] = (2.0, 6.0)
    drop_tilt: float = math.pi / 9
    drop_drag: float = 5.0

    def __post_init__(self) -> None:
        lo, hi = self.grasps
        if not (isinstance(lo, int) and isinstance(hi, int) and 1 <= lo <= hi):
            raise InputError(f"Preset.grasps must be integers 1 <= min <= max, got {self.grasps!r}")
        if not self.kinds or any(k not in ("bezier", "random") for k in self.kinds):
            raise InputError(f"Preset.kinds must map 'bezier' and/or 'random' to probabilities, got {self.kinds!r}")
        if any(p < 0 for p in self.kinds.values()) or abs(sum(self.kinds.values()) - 1.0) > 1e-9:
            raise InputError(f"Preset.kinds probabilities must be >= 0 and sum to 1, got {self.kinds!r}")
        if not 0.0 <= self.boundary <= 1.0:
            raise InputError(f"Preset.boundary must lie in [0, 1], got {self.boundary!r}")
        for name in ("distance", "lift", "middle", "step", "step_lift"):
            lo, hi = getattr(self, name)
            if not (0.0 <= lo <= hi) or (name == "middle" and hi > 1.0):
                raise InputError(f"Preset.{name} must be a range 0 <= min <= max, got {getattr(self, name)!r}")
        lo, hi = self.n_steps
        if not (isinstance(lo, int) and isinstance(hi, int) and 1 <= lo <= hi):
            raise InputError(f"Preset.n_steps must be integers 1 <= min <= max, got {self.n_steps!r}")
        if not (self.speed > 0 and self.hold >= 0 and self.between_speed > 0 and self.between_steps >= 0):
            raise InputError("Preset.speed and between_speed must be positive, hold and between_steps >= 0")
        if self.modes is not None:
            if not isinstance(self.modes, dict) or not self.modes or any(k not in _MODES for k in self.modes):
                raise InputError(f"Preset.modes must map some of {', '.join(_MODES)} to probabilities, got {self.modes!r}")
            if any(not p >= 0 for p in self.modes.values()) or abs(sum(self.modes.values()) - 1.0) > 1e-9:
                raise InputError(f"Preset.modes probabilities must be >= 0 and sum to 1, got {self.modes!r}")
        for name in ("drag_distance", "drag_lift", "drag_bend", "fold_reach", "fold_lift", "drop_height"):
            lo, hi = getattr(self, name)
            if not (0.0 <= lo <= hi):
                raise InputError(f"Preset.{name} must be a range 0 <= min <= max, got {getattr(self, name)!r}")
        if not self.drag_distance[1] > 0:
            raise InputError(f"Preset.drag_distance must reach above 0, got {self.drag_distance!r}")
        if not self.fold_reach[0] > 0 or self.fold_reach[1] > 1.0:
            raise InputError(f"Preset.fold_reach must lie in (0, 1], got {self.fold_reach!r}")
        for name in ("drag_spread", "fold_spread", "drop_tilt"):
            if not 0.0 <= getattr(self, name) <= math.pi:
                raise InputError(f"Preset.{name} must be an angle in [0, pi] radians, got {getattr(self, name)!r}")
        if not (math.isfinite(self.drop_drag) and self.drop_drag >= 0):
            raise InputError(f"Preset.drop_drag must be a non-negative number, got {self.drop_drag!r}")
        if not 0.0 <= self.fold_corner <= 1.0:
            raise InputError(f"Preset.fold_corner must lie in [0, 1], got {self.fold_corner!r}")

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
    "crumple": Preset(
        name="crumple",
        modes={"drag": 1 / 3, "fold": 1 / 3, "drop": 1 / 3},
        boundary=0.9,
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
