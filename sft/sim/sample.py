"""One settled cloth sample: reset, grasp, move, release (a few times), settle.

:func:`simulate_sample` is the entry point of the dataset generator. Everything random is drawn from
the ``rng`` it is given, in a fixed order, and MuJoCo is deterministic on one thread, so the same
seed gives byte-identical vertices in any process, with a fresh scene or a reused one.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from sft.sim.checks import self_intersections
from sft.sim.presets import Preset, get_preset
from sft.sim.scene import ClothScene, SimSettings
from sft.sim.trajectories import Trajectory, arc, bezier, drag, random_steps

__all__ = ["SimResult", "simulate_sample"]


@dataclass(frozen=True, eq=False)
class SimResult:
    """A settled sample.

    Attributes
    ----------
    verts : np.ndarray
        (V, 3) float32 settled vertex positions, template order and units (mid-surface: a cloth
        resting flat lies at z = radius).
    settled : bool
        True when the final settling met the speed criterion before its step cap.
    steps : int
        MuJoCo steps taken in all (moves, holds and settling).
    grasps : list of dict
        One JSON-serialisable dict per grasp: ``vertex`` (template index), ``kind``, ``distance``,
        ``lift`` (template units), ``move_steps`` (moving and holding), ``settle_steps`` (after the
        release) and the trajectory's other draws.
    seconds : float
        CPU seconds the sample took (``time.process_time``), the check below included.
    preset : str
    intersecting : int
        Pairs of triangles of the returned cloth that cross each other (0 unless every attempt
        failed).
    attempts : int
        Draws it took (see ``attempts`` of :func:`simulate_sample`); ``steps`` and ``grasps`` are
        those of the last, ``seconds`` counts them all.
    mode : str
        The mode of a preset with modes (``crumple``: 'drag', 'fold' or 'drop'); '' for the others.
        Such a sample has one entry in ``grasps``: a drag's has ``kind='drag'``, a fold's
        ``kind='arc'`` and ``grasp`` ('corner' or 'edge'), a drop's ``kind='drop'``, the hanging
        vertex, ``height`` (of the cloth's lowest point, template units), ``tilt`` and ``yaw``
        (radians), ``move_steps`` (holding) and ``fall_steps``.
    frames, frame_times, frame_held : np.ndarray or None
        With ``frames=(N, fps)`` (see :func:`simulate_sample`): (N, V, 3) float32 vertices at
        ``fps`` frames per second from the grasp's start; (N,) float32 their simulated times
        (seconds); (N,) bool whether the gripper held the cloth. None otherwise.
    """

    verts: np.ndarray
    settled: bool
    steps: int
    grasps: list = field(default_factory=list)
    seconds: float = 0.0
    preset: str = ""
    intersecting: int = 0
    attempts: int = 1
    mode: str = ""
    frames: np.ndarray | None = None
    frame_times: np.ndarray | None = None
    frame_held: np.ndarray | None = None


def _check_scene(scene: ClothScene, template, settings: SimSettings | None) -> None:
    if not isinstance(scene, ClothScene):
        raise TypeError(f"scene must be a ClothScene, got {type(scene).__name__}")
    if scene.grid_shape != tuple(template.grid_shape or ()) or not np.allclose(
        scene.rest, template.verts.detach().cpu().double().numpy(), rtol=0, atol=1e-6 * template.shorter_side
    ):
        raise ValueError("scene was built for another template; build it with ClothScene(template, settings)")
    if settings is not None and settings != scene.settings:
        raise ValueError("settings differ from the scene's; pass one or the other, or build the scene with them")


def _boundary(ny: int, nx: int) -> np.ndarray:
    j, i = np.divmod(np.arange(nx * ny), nx)
    return np.flatnonzero((i == 0) | (i == nx - 1) | (j == 0) | (j == ny - 1))


def _spacing(scene: ClothScene) -> float:
    """The larger grid spacing of the template (template units)."""
    rest, nx = scene.rest, scene.grid_shape[1]
    return max(float(rest[1, 0] - rest[0, 0]), float(rest[nx, 1] - rest[0, 1]))


def _floor(scene: ClothScene, verts: np.ndarray, grasped: int):
    """``floor(xy)``: where a move may end, the top of the cloth near ``xy`` plus one cloth thickness.

    The vertices within a few grid spacings of the grasped one (at rest) travel with it and are left
    out; an empty neighbourhood means the table.
    """
    rest = scene.rest
    spacing = _spacing(scene)
    near = np.linalg.norm(rest[:, :2] - rest[grasped, :2], axis=1) < 3.0 * spacing
    others = verts[~near]
    thickness = 2.0 * scene.settings.radius * scene.scale
    table = scene.settings.radius * scene.scale

    def floor(xy: np.ndarray) -> float:
        close = np.linalg.norm(others[:, :2] - xy, axis=1) < 1.5 * spacing
        return float(others[close, 2].max() + thickness) if close.any() else table

    return floor


def _uncovered(scene: ClothScene, verts: np.ndarray) -> np.ndarray:
    """(V,) bool: no other part of the cloth lies over the vertex (a gripper coming from above reaches it).

    Another part is a vertex more than three grid spacings away at rest, within one spacing in the
    plane and higher by more than the cloth's thickness.
    """
    rest = scene.rest
    spacing = _spacing(scene)
    thickness = 2.0 * scene.settings.radius * scene.scale
    covered = np.zeros(len(verts), dtype=bool)
    for lo in range(0, len(verts), 256):  # in chunks: (256, V) pairs at a time
        v, r = verts[lo : lo + 256], rest[lo : lo + 256]
        planar = np.linalg.norm(v[:, None, :2] - verts[None, :, :2], axis=-1)
        apart = np.linalg.norm(r[:, None, :2] - rest[None, :, :2], axis=-1) > 3.0 * spacing
        above = verts[None, :, 2] > v[:, None, 2] + thickness
        covered[lo : lo + 256] = np.any((planar < spacing) & apart & above, axis=1)
    return ~covered


def _trajectory(rng: np.random.Generator, preset: Preset, scene: ClothScene, start, verts, floor) -> Trajectory:
    kinds = sorted(preset.kinds)
    kind = kinds[int(rng.choice(len(kinds), p=[preset.kinds[k] for k in kinds]))]
    common = {"scale": scene.scale, "floor": floor, "speed": preset.speed, "timestep": scene.settings.timestep}
    if kind == "bezier":
        return bezier(rng, start, distance=preset.distance, lift=preset.lift, middle=preset.middle, targets=verts, **common)
    n_steps = int(rng.integers(preset.n_steps[0], preset.n_steps[1] + 1))
    return random_steps(rng, start, n_steps=n_steps, step=preset.step, lift=preset.step_lift, **common)


def _run(scene: ClothScene, recipe: Preset, rng: np.random.Generator) -> tuple[bool, list]:
    """One attempt: reset, the grasps of ``recipe``, settle. Returns ``(settled, grasps)``."""
    dt = scene.settings.timestep
    boundary = _boundary(*scene.grid_shape)
    scene.reset(rng)
    n_grasps = int(rng.integers(recipe.grasps[0], recipe.grasps[1] + 1))
    grasps, settled = [], False
    for g in range(n_grasps):
        verts = scene.vertices()
        # Only vertices a gripper can reach from above: lifting a covered one pulls it through the layer over it.
        free = np.flatnonzero(_uncovered(scene, verts)) if g else np.arange(scene.num_verts)
        if free.size == 0:
            free = np.arange(scene.num_verts)
        pool = np.intersect1d(boundary, free) if rng.random() < recipe.boundary else free
        if pool.size == 0:
            pool = free
        vertex = int(pool[rng.integers(pool.size)])
        traj = _trajectory(rng, recipe, scene, verts[vertex], verts, _floor(scene, verts, vertex))
        first = scene.mj_steps
        scene.grasp(vertex)
        for p in traj.waypoints[1:]:
            scene.move_grasp(p)
            scene.step()
        scene.step(round(recipe.hold / dt))
        scene.release()
        n_move = scene.mj_steps - first
        if g + 1 < n_grasps:
            n_settle, _ = scene.settle(recipe.between_steps, speed=recipe.between_speed)
        else:
            n_settle, settled = scene.settle()
        grasps.append({"vertex": vertex, **traj.info(), "move_steps": n_move, "settle_steps": n_settle})
    return settled, grasps


#: Shortest step of a dropped cloth's fall (seconds): see :meth:`ClothScene.fall`.
_FALL_MIN_TIMESTEP = 0.002
#: Cap on the steps of a fall.
_FALL_MAX_STEPS = 1000


def _corners(ny: int, nx: int) -> np.ndarray:
    return np.array([0, nx - 1, (ny - 1) * nx, ny * nx - 1])


def _pick(rng: np.random.Generator, scene: ClothScene, recipe: Preset) -> int:
    """A vertex: a boundary one with probability ``recipe.boundary``, else any (the cloth is flat)."""
    pool = _boundary(*scene.grid_shape) if rng.random() < recipe.boundary else np.arange(scene.num_verts)
    return int(pool[rng.integers(pool.size)])


def _turn(v: np.ndarray, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1]])


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """(3, 3) rotation by ``angle`` about the unit ``axis`` (Rodrigues)."""
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)


def _hanging(flat: np.ndarray, vertex: int, yaw: float, tilt: float, tilt_axis: float) -> np.ndarray:
    """(V, 3) ``flat`` (a flat cloth, template units) turned rigidly to hang from ``vertex``.

    The planar direction ``u`` from the vertex to the cloth's centre is turned to point down (-z)
    and the cloth's normal to the horizontal direction at angle ``yaw``; then the whole is tilted by
    ``tilt`` about the horizontal axis at angle ``tilt_axis``. The vertex stays where it was.
    """
    u = flat[:, :2].mean(0) - flat[vertex, :2]
    norm = np.linalg.norm(u)
    u = u / norm if norm > 1e-9 else np.array([1.0, 0.0])
    src = np.stack([[u[0], u[1], 0.0], [-u[1], u[0], 0.0], [0.0, 0.0, 1.0]], axis=1)  # u, z x u, z
    normal = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    down = np.array([0.0, 0.0, -1.0])
    dst = np.stack([down, np.cross(normal, down), normal], axis=1)
    rot = _rotation(np.array([np.cos(tilt_axis), np.sin(tilt_axis), 0.0]), tilt) @ dst @ src.T
    return flat[vertex] + (flat - flat[vertex]) @ rot.T


def _fold_target(rng: np.random.Generator, scene: ClothScene, recipe: Preset, verts: np.ndarray) -> tuple[int, np.ndarray, str]:
    """``(vertex, target xy, 'corner' | 'edge')`` of a fold of the flat cloth ``verts``."""
    ny, nx = scene.grid_shape
    corners = _corners(ny, nx)
    if rng.random() < recipe.fold_corner or nx < 3 or ny < 3:
        k = int(rng.integers(4))
        vertex, across, where = int(corners[k]), verts[corners[3 - k], :2] - verts[corners[k], :2], "corner"
    else:
        edge = np.setdiff1d(_boundary(ny, nx), corners)
        vertex = int(edge[rng.integers(edge.size)])
        j, i = divmod(vertex, nx)
        lo, hi = verts[:, :2].min(0), verts[:, :2].max(0)
        if i == 0 or i == nx - 1:
            across = np.array([hi[0] - lo[0], 0.0]) * (1.0 if i == 0 else -1.0)
        else:
            across = np.array([0.0, hi[1] - lo[1]]) * (1.0 if j == 0 else -1.0)
        where = "edge"
    reach = rng.uniform(*recipe.fold_reach)
    angle = rng.uniform(-recipe.fold_spread, recipe.fold_spread)
    return vertex, verts[vertex, :2] + reach * _turn(across, angle), where


def _move(scene: ClothScene, recipe: Preset, vertex: int, traj: Trajectory) -> int:
    """Grasp ``vertex``, follow ``traj``, hold, open; the steps it took."""
    first = scene.mj_steps
    scene.grasp(vertex)
    for p in traj.waypoints[1:]:
        scene.move_grasp(p)
        scene.step()
    scene.step(round(recipe.hold / scene.settings.timestep))
    scene.release()
    return scene.mj_steps - first


def _run_modes(scene: ClothScene, recipe: Preset, rng: np.random.Generator) -> tuple[bool, list, str]:
    """One attempt of a preset with ``modes``: reset, one drag, fold or drop, settle.

    Returns ``(settled, grasps, mode)``.
    """
    s = scene.settings
    scene.reset(rng)
    modes = sorted(recipe.modes)
    mode = modes[int(rng.choice(len(modes), p=[recipe.modes[k] for k in modes]))]
    verts = scene.vertices()
    common = {"speed": recipe.speed, "timestep": s.timestep}
    if mode == "drag":
        vertex = _pick(rng, scene, recipe)
        away = verts[vertex, :2] - verts[:, :2].mean(0)
        traj = drag(
            rng, verts[vertex], scale=scene.scale, direction=away if np.linalg.norm(away) > 1e-9 else None,
            spread=recipe.drag_spread, distance=recipe.drag_distance, lift=recipe.drag_lift, bend=recipe.drag_bend,
            floor=_floor(scene, verts, vertex), **common,
        )  # fmt: skip
        info = {"vertex": vertex, **traj.info(), "move_steps": _move(scene, recipe, vertex, traj)}
    elif mode == "fold":
        vertex, target, where = _fold_target(rng, scene, recipe, verts)
        distance = float(np.linalg.norm(target - verts[vertex, :2]))
        lift = rng.uniform(*recipe.fold_lift) * distance
        middle = rng.uniform(*recipe.middle)
        traj = arc(
            verts[vertex], [target[0], target[1], 0.0], lift=lift, middle=middle, floor=_floor(scene, verts, vertex),
            speed=recipe.speed * scene.scale, timestep=s.timestep,
        )  # fmt: skip
        info = {"vertex": vertex, "grasp": where, **traj.info(), "move_steps": _move(scene, recipe, vertex, traj)}
    else:
        vertex = _pick(rng, scene, recipe)
        height = rng.uniform(*recipe.drop_height) * scene.scale
        yaw, tilt_axis = rng.uniform(0.0, 2.0 * np.pi, size=2)
        tilt = rng.uniform(0.0, recipe.drop_tilt)
        pose = _hanging(verts, vertex, yaw, tilt, tilt_axis)
        pose[:, :2] += verts[:, :2].mean(0) - pose[:, :2].mean(0)
        pose[:, 2] += height + s.radius * scene.scale - pose[:, 2].min()
        scene.place(pose)
        first = scene.mj_steps
        scene.grasp(vertex)
        scene.step(round(recipe.hold / s.timestep))
        scene.release()
        n_hold = scene.mj_steps - first
        n_fall, _ = scene.fall(_FALL_MAX_STEPS, min_timestep=_FALL_MIN_TIMESTEP, drag=recipe.drop_drag)
        info = {
            "vertex": vertex, "kind": "drop", "height": float(height), "tilt": float(tilt), "yaw": float(yaw),
            "move_steps": n_hold, "fall_steps": n_fall,
        }  # fmt: skip
    if mode == "drop":
        # A pile: it can take a while to stop toppling, and it sinks into the table under long steps.
        n_settle, settled = scene.settle(2 * s.max_settle_steps, max_timestep=s.timestep)
    else:
        n_settle, settled = scene.settle()
    return settled, [{**info, "settle_steps": n_settle}], mode


class _Recorder:
    """Keeps the cloth's vertices at every multiple of ``1 / fps`` seconds of simulated time."""

    def __init__(self, fps: float) -> None:
        self.period = 1.0 / float(fps)
        self.frames: list[np.ndarray] = []
        self.times: list[float] = []
        self.held: list[bool] = []

    def __call__(self, scene: ClothScene) -> None:
        """After a step: the frames whose time has come (each the state at the first step at or
        after its time). A clock that went back means a new attempt: it starts again."""
        now = float(scene.data.time)
        if self.times and now + 1e-9 < self.times[-1]:
            self.frames, self.times, self.held = [], [], []
        while len(self.times) * self.period <= now + 1e-9:  # a long step may pass two frame times
            self.frames.append(scene.vertices().astype(np.float32))
            self.times.append(len(self.times) * self.period)
            self.held.append(scene.grasped is not None)

    def window(self, final: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The first ``count`` frames from the grasp's start, then the settled ``final`` state at
        the next frame times while fewer were recorded (the cloth lies still)."""
        frames, times, held = list(self.frames[:count]), list(self.times[:count]), list(self.held[:count])
        while len(frames) < count:
            frames.append(final.astype(np.float32))
            times.append(len(times) * self.period)
            held.append(False)
        return np.stack(frames), np.asarray(times, np.float32), np.asarray(held, bool)


def simulate_sample(
    template,
    rng: np.random.Generator,
    *,
    preset: str | Preset = "paper",
    settings: SimSettings | None = None,
    scene: ClothScene | None = None,
    attempts: int = 3,
    frames: tuple[int, float] | None = None,
) -> SimResult:
    """Simulate one deformed cloth: grasps from ``preset``, then settle.

    Each grasp takes a vertex that no other part of the cloth covers (a boundary one with
    probability ``preset.boundary``, else any), moves it along a trajectory of the kind drawn from
    ``preset.kinds`` (Bezier targets are cloth vertices; a move ends on top of the cloth it lands
    on, never inside it), holds still for ``preset.hold`` seconds and opens. Before the next grasp
    the cloth settles loosely (``preset.between_speed``), after the last one fully
    (``settings.settle_speed``).

    A preset with ``modes`` (``crumple``) instead draws one mode per sample, a drag, a fold or a
    drop (see :mod:`sft.sim.presets`), and settles; ``SimResult.mode`` says which.

    A settled cloth whose triangles cross each other (self-collision misses some sharp creases and
    fast flaps: about 3% of ``folds`` samples, none of 200 ``paper`` ones) is drawn again, from
    the same ``rng``, up to ``attempts`` times in all; the result says how many it took. A preset
    with modes also draws again a cloth that has not settled within its step cap, or that is
    pressed into the table by more than the flex radius (the quality report's bound).

    Parameters
    ----------
    template : sft.Template
        A flat grid template (``grid_shape`` set), e.g. ``sft.Template.grid()``.
    rng : np.random.Generator
        Source of every random draw.
    preset : {'paper', 'folds', 'crumple'} or Preset
        The grasp recipe (see :mod:`sft.sim.presets`).
    settings : SimSettings, optional
        Simulation settings; default ``SimSettings()`` (or the scene's).
    scene : ClothScene, optional
        A scene built for this template to reuse (a worker builds one and loops); it is reset
        fully, so the result equals a fresh scene's.
    attempts : int
        Most draws to get a cloth that does not pass through itself (1 keeps the first).
    frames : (int, float), optional
        ``(N, fps)``: also record N frames at ``fps`` frames per second of simulated time from the
        grasp's start (the result's ``frames``; frame k is the state at the first step at or after
        k / fps seconds). A run shorter than N frames ends with the settled cloth repeated (it lies
        still); a longer one is cut (the sequence ends before the cloth has settled). Recording
        only reads the state: ``verts`` is the same with or without it.

    Returns
    -------
    SimResult

    Raises
    ------
    ValueError
        Unknown preset (the message lists them), a template that is not a flat grid, or a scene
        built for another template or other settings.
    """
    t0 = time.process_time()
    recipe = get_preset(preset)
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    if isinstance(attempts, bool) or not isinstance(attempts, (int, np.integer)) or attempts < 1:
        raise ValueError(f"attempts must be an integer >= 1, got {attempts!r}")
    recorder = None
    if frames is not None:
        count, fps = frames
        if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < 1:
            raise ValueError(f"frames: the frame count must be an integer >= 1, got {count!r}")
        if not (isinstance(fps, (int, float)) and np.isfinite(fps) and fps > 0):
            raise ValueError(f"frames: fps must be a positive number, got {fps!r}")
        recorder = _Recorder(fps)
    if scene is None:
        scene = ClothScene(template, settings)
    else:
        _check_scene(scene, template, settings)
    scene.on_step = recorder
    try:
        return _simulate(scene, recipe, rng, attempts, recorder, None if frames is None else int(frames[0]), t0)
    finally:
        scene.on_step = None


def _simulate(scene: ClothScene, recipe: Preset, rng: np.random.Generator, attempts: int, recorder, count, t0) -> SimResult:
    mode = ""
    for attempt in range(1, int(attempts) + 1):
        if recipe.modes is None:
            settled, grasps = _run(scene, recipe, rng)
        else:
            settled, grasps, mode = _run_modes(scene, recipe, rng)
        verts = scene.vertices().astype(np.float32)
        crossing = len(self_intersections(verts, scene.faces))
        # presets with modes also redraw a cloth still moving, or pressed into the table by more than its radius
        failed = recipe.modes is not None and (
            not settled or float(verts[:, 2].min()) < -scene.settings.radius * scene.scale
        )
        if crossing == 0 and not failed:
            break
    sequence = (None, None, None) if recorder is None else recorder.window(verts, count)
    return SimResult(
        verts=verts,
        settled=bool(settled),
        steps=int(scene.mj_steps),
        grasps=grasps,
        seconds=time.process_time() - t0,
        preset=recipe.name,
        intersecting=int(crossing),
        attempts=attempt,
        mode=mode,
        frames=sequence[0],
        frame_times=sequence[1],
        frame_held=sequence[2],
    )
