"""Gripper trajectories: where the grasped vertex goes, one waypoint per simulation step.

Two kinds from the report (section 4.1, figure 3):

- :func:`random_steps`: a few random planar steps of the grasped vertex, each at a random height;
- :func:`bezier`: a targeted move along a quadratic Bezier curve from the grasped vertex to a target
  at planar distance ``distance``, through a middle high point that lies between them in the plane
  and is lifted by ``lift``.

Two more for the ``crumple`` preset (:mod:`sft.sim.presets`):

- :func:`arc`: the same Bezier move to a given target (a fold lays a corner or an edge over the
  cloth at a point chosen from the cloth's shape);
- :func:`drag`: a low pull along the table on a planar curve, lifted by a little.

Ranges are for the report's cloth (shorter side 4) and are multiplied by ``scale`` (pass
``template.shorter_side / 4``). Speeds are in the same scaled units per second, so the number of
waypoints (simulation steps) does not depend on the template's size.

Timing. Every move follows the minimum-jerk profile ``s(u) = 10 u^3 - 15 u^4 + 6 u^5`` of its
normalised time ``u`` in [0, 1]: the gripper starts and stops at rest with zero acceleration, so it
does not whip the cloth. Its peak speed is 1.875 times the mean speed, and a move of length ``L``
takes ``max(min_duration, L / speed)`` seconds.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

__all__ = ["Trajectory", "minimum_jerk", "bezier", "random_steps", "arc", "drag"]


@dataclass(frozen=True, eq=False)
class Trajectory:
    """Waypoints of the gripper, one per simulation step, and what was drawn.

    Attributes
    ----------
    waypoints : np.ndarray
        (T, 3) float64 positions; ``waypoints[0]`` is the grasped vertex.
    kind : {'bezier', 'random', 'arc', 'drag'}
    distance : float
        Planar distance from the first to the last waypoint.
    lift : float
        The drawn lift: the Bezier middle point's height above the higher end point (``bezier``,
        ``arc``), the highest random-step knot above the start, or the drag's height above the start.
    params : dict
        The other draws (JSON-serialisable).
    """

    waypoints: np.ndarray
    kind: str
    distance: float
    lift: float
    params: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.waypoints.shape[0])

    def info(self) -> dict:
        """``kind``, ``distance``, ``lift`` and ``params`` as one JSON-serialisable dict."""
        return {"kind": self.kind, "distance": float(self.distance), "lift": float(self.lift), **self.params}


def minimum_jerk(u: np.ndarray) -> np.ndarray:
    """The minimum-jerk progress ``10 u^3 - 15 u^4 + 6 u^5`` of normalised time ``u`` (clipped to [0, 1])."""
    u = np.clip(np.asarray(u, dtype=np.float64), 0.0, 1.0)
    return u**3 * (10.0 + u * (-15.0 + 6.0 * u))


def _check_rng(rng) -> None:
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")


def _check_point(start, name: str = "start") -> np.ndarray:
    p = np.asarray(start, dtype=np.float64)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise ValueError(f"{name} must be a finite (3,) position, got shape {p.shape}")
    return p


def _check_range(value, name: str, *, low: float = 0.0) -> tuple[float, float]:
    try:
        a, b = (float(v) for v in value)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a (min, max) pair of numbers, got {value!r}") from None
    if not (np.isfinite(a) and np.isfinite(b) and low <= a <= b):
        raise ValueError(f"{name} must satisfy {low:g} <= min <= max, got {value!r}")
    return a, b


def _check_positive(value, name: str) -> float:
    if not (isinstance(value, (int, float)) and np.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a positive number, got {value!r}")
    return float(value)


def _num_samples(length: float, *, speed: float, timestep: float, min_duration: float) -> int:
    duration = max(min_duration, length / speed)
    return max(2, math.ceil(duration / timestep) + 1)


def _floor_at(floor, xy: np.ndarray) -> float:
    z = float(floor(np.asarray(xy, dtype=np.float64)))
    if not np.isfinite(z):
        raise ValueError(f"floor must return a finite height, got {z!r}")
    return z


def bezier(
    rng: np.random.Generator,
    start,
    *,
    scale: float = 1.0,
    distance: tuple[float, float] = (1.0, 3.5),
    lift: tuple[float, float] = (0.1, 0.3),
    middle: tuple[float, float] = (0.3, 0.7),
    targets: np.ndarray | None = None,
    floor: Callable[[np.ndarray], float] | None = None,
    speed: float = 2.0,
    timestep: float = 0.016,
    min_duration: float = 0.5,
) -> Trajectory:
    """A quadratic Bezier move of the grasped vertex through a lifted middle point to a target.

    The report's three points: the start ``p0`` (the grasped vertex), the target ``p2`` at planar
    distance ``d`` (drawn in ``distance * scale``), and a middle high point ``m`` whose plane
    coordinates lie at fraction ``w`` (drawn in ``middle``) of the way from ``p0`` to ``p2`` and which
    is lifted by ``h`` (drawn in ``lift * scale``) above the higher end. The curve
    ``B(t) = (1-t)^2 p0 + 2 t (1-t) c + t^2 p2`` passes through ``m`` at ``t = 1/2``, so its control
    point is ``c = 2 m - (p0 + p2) / 2``; with both ends at one height, ``m`` is the apex and the
    gripper rises exactly ``h``. The target is at the start's height, or at ``floor`` there when that
    is higher.

    Parameters
    ----------
    rng : np.random.Generator
    start : array_like
        (3,) position of the grasped vertex.
    scale : float
        Multiplies ``distance``, ``lift`` and ``speed`` (``template.shorter_side / 4``).
    distance, lift, middle : (float, float)
        Ranges (min, max) of the planar distance to the target, of the middle point's lift, and
        of the middle point's fraction of the way (within [0, 1]).
    targets : np.ndarray, optional
        (N, 3) candidate target points (the cloth's vertices: the report picks a target vertex). The
        target is drawn among those whose planar distance lies in the range; without any, or when
        none qualifies, it is drawn in a uniformly random direction.
    floor : callable, optional
        ``floor(xy) -> z``: the lowest height at which the move may end at planar point ``xy`` (the
        top of the cloth there, so that the vertex is laid on it rather than pushed through it).
    speed : float
        Mean speed of the move (scaled units per second).
    timestep : float
        Seconds between waypoints (the simulation step).
    min_duration : float
        Shortest move, in seconds.

    Returns
    -------
    Trajectory
        ``kind='bezier'``; ``lift`` is ``h``; ``params`` holds ``middle`` (``w``), ``target`` and
        ``apex`` (the middle point ``m``), 3 floats each but ``middle``.

    Examples
    --------
    >>> traj = bezier(np.random.default_rng(0), [0.0, 0.0, 0.02])
    >>> traj.waypoints.shape[1], bool(1.0 <= traj.distance <= 3.5), bool(0.1 <= traj.lift <= 0.3)
    (3, True, True)
    """
    _check_rng(rng)
    p0 = _check_point(start)
    scale = _check_positive(scale, "scale")
    d_lo, d_hi = _check_range(distance, "distance")
    h_lo, h_hi = _check_range(lift, "lift")
    w_lo, w_hi = _check_range(middle, "middle")
    if w_hi > 1.0:
        raise ValueError(f"middle must lie within [0, 1], got {middle!r}")
    speed = _check_positive(speed, "speed") * scale
    timestep = _check_positive(timestep, "timestep")

    p2 = None
    if targets is not None:
        pts = np.asarray(targets, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"targets must have shape (N, 3), got {pts.shape}")
        planar = np.linalg.norm(pts[:, :2] - p0[:2], axis=1)
        ok = np.flatnonzero((planar >= d_lo * scale) & (planar <= d_hi * scale))
        if ok.size:
            p2 = np.array([*pts[ok[rng.integers(ok.size)], :2], p0[2]])
    if p2 is None:
        d = rng.uniform(d_lo, d_hi) * scale
        theta = rng.uniform(0.0, 2.0 * np.pi)
        p2 = p0 + np.array([d * np.cos(theta), d * np.sin(theta), 0.0])
    if floor is not None:
        p2[2] = max(p2[2], _floor_at(floor, p2[:2]))
    w = rng.uniform(w_lo, w_hi)
    h = rng.uniform(h_lo, h_hi) * scale
    return _bezier_move(p0, p2, w, h, "bezier", speed=speed, timestep=timestep, min_duration=min_duration)


def _bezier_move(p0, p2, w: float, h: float, kind: str, *, speed: float, timestep: float, min_duration: float) -> Trajectory:
    """The Bezier move from ``p0`` to ``p2`` through the middle point at fraction ``w``, lifted by ``h``."""
    mid = p0 + w * (p2 - p0)
    mid[2] = max(p0[2], p2[2]) + h
    c = 2.0 * mid - 0.5 * (p0 + p2)

    # Arc length from a fine sampling, for the duration only.
    fine = _bezier_points(p0, c, p2, np.linspace(0.0, 1.0, 65))
    length = float(np.linalg.norm(np.diff(fine, axis=0), axis=1).sum())
    n = _num_samples(length, speed=speed, timestep=timestep, min_duration=min_duration)
    waypoints = _bezier_points(p0, c, p2, minimum_jerk(np.linspace(0.0, 1.0, n)))
    waypoints[0], waypoints[-1] = p0, p2  # exact ends
    return Trajectory(
        waypoints=waypoints,
        kind=kind,
        distance=float(np.linalg.norm(p2[:2] - p0[:2])),
        lift=float(h),
        params={"middle": float(w), "target": [float(v) for v in p2], "apex": [float(v) for v in mid]},
    )


def _bezier_points(p0: np.ndarray, c: np.ndarray, p2: np.ndarray, t: np.ndarray) -> np.ndarray:
    t = t[:, None]
    return (1 - t) ** 2 * p0 + 2 * t * (1 - t) * c + t**2 * p2


def random_steps(
    rng: np.random.Generator,
    start,
    *,
    scale: float = 1.0,
    n_steps: int = 3,
    step: tuple[float, float] = (0.3, 1.0),
    lift: tuple[float, float] = (0.1, 0.3),
    turn: float = np.pi / 2,
    floor: Callable[[np.ndarray], float] | None = None,
    speed: float = 2.0,
    timestep: float = 0.016,
    min_duration: float = 0.25,
) -> Trajectory:
    """Random steps of the grasped vertex: a walk of ``n_steps`` planar moves, each to a random height.

    Step ``k`` moves the gripper by a planar length drawn in ``step * scale``, in a direction turned
    from the previous one by an angle drawn in ``[-turn, turn]`` (the first direction is uniform), to
    a knot ``h_k`` (drawn in ``lift * scale``) above the start; the last step puts the vertex back at
    the start's height. Knots never go below ``floor``. Each step follows the minimum-jerk profile,
    so the gripper comes to rest at every knot.

    Parameters
    ----------
    rng : np.random.Generator
    start : array_like
        (3,) position of the grasped vertex.
    scale : float
        Multiplies ``step``, ``lift`` and ``speed``.
    n_steps : int
        Number of steps (>= 1).
    step, lift : (float, float)
        Ranges of each step's planar length and of the knot heights above the start.
    turn : float
        Largest change of direction between steps, radians in [0, pi].
    floor : callable, optional
        ``floor(xy) -> z``, the lowest height of a knot at planar point ``xy``.
    speed, timestep, min_duration :
        As in :func:`bezier` (``min_duration`` per step).

    Returns
    -------
    Trajectory
        ``kind='random'``; ``lift`` is the highest knot above the start; ``params`` holds
        ``n_steps`` and ``knots`` ((n_steps + 1) x 3 nested list).

    Examples
    --------
    >>> traj = random_steps(np.random.default_rng(0), [0.0, 0.0, 0.02], n_steps=3)
    >>> len(traj.params["knots"]), bool(traj.distance <= 3 * 1.0)
    (4, True)
    """
    _check_rng(rng)
    p0 = _check_point(start)
    scale = _check_positive(scale, "scale")
    if not (isinstance(n_steps, (int, np.integer)) and n_steps >= 1):
        raise ValueError(f"n_steps must be an integer >= 1, got {n_steps!r}")
    n_steps = int(n_steps)
    s_lo, s_hi = _check_range(step, "step")
    h_lo, h_hi = _check_range(lift, "lift")
    if not (0.0 <= turn <= np.pi):
        raise ValueError(f"turn must lie in [0, pi], got {turn!r}")
    speed = _check_positive(speed, "speed") * scale
    timestep = _check_positive(timestep, "timestep")

    knots = [p0]
    heading = rng.uniform(0.0, 2.0 * np.pi)
    for k in range(n_steps):
        if k:
            heading += rng.uniform(-turn, turn)
        length = rng.uniform(s_lo, s_hi) * scale
        height = rng.uniform(h_lo, h_hi) * scale
        prev = knots[-1]
        xy = prev[:2] + length * np.array([np.cos(heading), np.sin(heading)])
        z = p0[2] if k == n_steps - 1 else p0[2] + height
        if floor is not None:
            z = max(z, _floor_at(floor, xy))
        knots.append(np.array([xy[0], xy[1], z]))
    knots = np.stack(knots)

    pieces = [knots[:1]]
    for a, b in itertools.pairwise(knots):
        n = _num_samples(float(np.linalg.norm(b - a)), speed=speed, timestep=timestep, min_duration=min_duration)
        s = minimum_jerk(np.linspace(0.0, 1.0, n))[1:, None]
        pieces.append(a + s * (b - a))
    waypoints = np.concatenate(pieces, axis=0)
    return Trajectory(
        waypoints=waypoints,
        kind="random",
        distance=float(np.linalg.norm(knots[-1, :2] - p0[:2])),
        lift=float((knots[:, 2] - p0[2]).max()),
        params={"n_steps": n_steps, "knots": knots.tolist()},
    )


def arc(
    start,
    target,
    *,
    lift: float,
    middle: float = 0.5,
    floor: Callable[[np.ndarray], float] | None = None,
    speed: float = 2.0,
    timestep: float = 0.016,
    min_duration: float = 0.5,
) -> Trajectory:
    """The Bezier move of :func:`bezier` to a given ``target``: a fold lays the grasped vertex there.

    Nothing is drawn: the middle point lies at fraction ``middle`` of the way from ``start`` to
    ``target`` in the plane and ``lift`` above the higher end; the target is at the start's height,
    or at ``floor`` there when that is higher.

    Parameters
    ----------
    start, target : array_like
        (3,) positions of the grasped vertex and of where it is laid (only the target's plane
        coordinates are used).
    lift : float
        Height of the middle point above the higher end (template units).
    middle : float
        Fraction of the way, in [0, 1].
    floor, speed, timestep, min_duration :
        As in :func:`bezier` (``speed`` in template units per second: no ``scale`` here).

    Returns
    -------
    Trajectory
        ``kind='arc'``; ``params`` holds ``middle``, ``target`` and ``apex``.

    Examples
    --------
    >>> traj = arc([0.0, 0.0, 0.03], [2.0, 0.0, 0.0], lift=1.0)
    >>> traj.waypoints[-1].tolist(), round(float(traj.waypoints[:, 2].max()), 2)
    ([2.0, 0.0, 0.03], 1.03)
    """
    p0 = _check_point(start)
    p2 = _check_point(target, "target").copy()
    p2[2] = p0[2]
    if not (isinstance(lift, (int, float)) and np.isfinite(lift) and lift >= 0):
        raise ValueError(f"lift must be a non-negative number, got {lift!r}")
    if not (isinstance(middle, (int, float)) and 0.0 <= middle <= 1.0):
        raise ValueError(f"middle must lie within [0, 1], got {middle!r}")
    speed = _check_positive(speed, "speed")
    timestep = _check_positive(timestep, "timestep")
    if floor is not None:
        p2[2] = max(p2[2], _floor_at(floor, p2[:2]))
    return _bezier_move(p0, p2, float(middle), float(lift), "arc", speed=speed, timestep=timestep, min_duration=min_duration)


def drag(
    rng: np.random.Generator,
    start,
    *,
    scale: float = 1.0,
    direction=None,
    spread: float = np.pi,
    distance: tuple[float, float] = (1.0, 3.0),
    lift: tuple[float, float] = (0.0, 0.2),
    bend: tuple[float, float] = (0.0, 0.5),
    floor: Callable[[np.ndarray], float] | None = None,
    speed: float = 2.0,
    timestep: float = 0.016,
    min_duration: float = 0.5,
    ramp: float = 0.15,
) -> Trajectory:
    """A low pull of the grasped vertex along the table, on a planar curve.

    The heading is ``direction``'s angle turned by an angle drawn in ``[-spread, spread]``
    (``direction=None``: uniform). The end point ``p2`` lies at planar distance ``d`` (drawn in
    ``distance * scale``) along the heading; the path in the plane is the quadratic Bezier curve from
    ``p0`` to ``p2`` whose control point is the midpoint pushed sideways by ``b d`` (``|b|`` drawn in
    ``bend``, its sign uniform), so the pull turns and the cloth behind it bunches. The gripper rises
    by ``h`` (drawn in ``lift * scale``) over the first ``ramp`` of the move's time and comes back to
    the start's height (or ``floor`` at the end, when higher) over the last ``ramp``:
    ``z(u) = z0 + h s(u / ramp) s((1 - u) / ramp)`` with ``s`` the minimum-jerk profile; the planar
    motion follows the minimum-jerk profile of the whole move.

    Parameters
    ----------
    rng : np.random.Generator
    start : array_like
        (3,) position of the grasped vertex.
    scale : float
        Multiplies ``distance``, ``lift`` and ``speed``.
    direction : array_like, optional
        (2,) planar direction to pull along (e.g. away from the cloth).
    spread : float
        Largest turn of the heading from ``direction``, radians in [0, pi].
    distance, lift, bend : (float, float)
        Ranges of the planar distance, of the height, and of the sideways push of the control point
        as a fraction of the distance.
    floor : callable, optional
        ``floor(xy) -> z``, the lowest height at which the pull may end.
    speed, timestep, min_duration :
        As in :func:`bezier`.
    ramp : float
        Fraction of the move's time over which the gripper rises (and, at the end, comes down), in
        (0, 0.5].

    Returns
    -------
    Trajectory
        ``kind='drag'``; ``lift`` is ``h``; ``params`` holds ``heading`` (radians), ``bend`` (signed
        ``b``) and ``target``.

    Examples
    --------
    >>> traj = drag(np.random.default_rng(0), [0.0, 0.0, 0.03], direction=[1.0, 0.0], spread=0.5)
    >>> bool(1.0 <= traj.distance <= 3.0), bool(traj.waypoints[:, 2].max() <= 0.03 + traj.lift + 1e-12)
    (True, True)
    """
    _check_rng(rng)
    p0 = _check_point(start)
    scale = _check_positive(scale, "scale")
    d_lo, d_hi = _check_range(distance, "distance")
    h_lo, h_hi = _check_range(lift, "lift")
    b_lo, b_hi = _check_range(bend, "bend")
    if not (0.0 <= spread <= np.pi):
        raise ValueError(f"spread must lie in [0, pi], got {spread!r}")
    if not (0.0 < ramp <= 0.5):
        raise ValueError(f"ramp must lie in (0, 0.5], got {ramp!r}")
    speed = _check_positive(speed, "speed") * scale
    timestep = _check_positive(timestep, "timestep")
    if direction is None:
        heading = rng.uniform(0.0, 2.0 * np.pi)
    else:
        u = np.asarray(direction, dtype=np.float64)
        if u.shape != (2,) or not np.all(np.isfinite(u)) or not np.any(u):
            raise ValueError(f"direction must be a finite, non-zero (2,) vector, got {direction!r}")
        heading = float(np.arctan2(u[1], u[0])) + rng.uniform(-spread, spread)
    d = rng.uniform(d_lo, d_hi) * scale
    b = rng.uniform(b_lo, b_hi) * (1.0 if rng.random() < 0.5 else -1.0)
    h = rng.uniform(h_lo, h_hi) * scale

    along = np.array([np.cos(heading), np.sin(heading)])
    side = np.array([-along[1], along[0]])
    a, p2 = p0[:2], p0[:2] + d * along
    c = 0.5 * (a + p2) + b * d * side
    z_end = p0[2] if floor is None else max(p0[2], _floor_at(floor, p2))

    fine = _bezier_points(a, c, p2, np.linspace(0.0, 1.0, 65))
    length = float(np.linalg.norm(np.diff(fine, axis=0), axis=1).sum())
    n = _num_samples(length, speed=speed, timestep=timestep, min_duration=min_duration)
    u = np.linspace(0.0, 1.0, n)
    xy = _bezier_points(a, c, p2, minimum_jerk(u))
    up, down = minimum_jerk(u / ramp), minimum_jerk((1.0 - u) / ramp)
    z = p0[2] + (z_end - p0[2]) * (1.0 - down) + h * up * down
    waypoints = np.concatenate([xy, z[:, None]], axis=1)
    waypoints[0] = p0
    return Trajectory(
        waypoints=waypoints,
        kind="drag",
        distance=float(np.linalg.norm(p2 - a)),
        lift=float(h),
        params={"heading": float(heading), "bend": float(b), "target": [float(p2[0]), float(p2[1]), float(z_end)]},
    )
