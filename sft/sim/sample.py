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
from sft.sim.trajectories import Trajectory, bezier, random_steps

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
        Pairs of triangles of the settled cloth that cross each other: 0 unless every attempt
        crossed itself.
    attempts : int
        Draws it took (see ``attempts`` of :func:`simulate_sample`); ``steps`` and ``grasps`` are
        those of the last, ``seconds`` counts them all.
    """

    verts: np.ndarray
    settled: bool
    steps: int
    grasps: list = field(default_factory=list)
    seconds: float = 0.0
    preset: str = ""
    intersecting: int = 0
    attempts: int = 1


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


def simulate_sample(
    template,
    rng: np.random.Generator,
    *,
    preset: str | Preset = "paper",
    settings: SimSettings | None = None,
    scene: ClothScene | None = None,
    attempts: int = 3,
) -> SimResult:
    """Simulate one deformed cloth: grasps from ``preset``, then settle.

    Each grasp takes a vertex that no other part of the cloth covers (a boundary one with
    probability ``preset.boundary``, else any), moves it along a trajectory of the kind drawn from
    ``preset.kinds`` (Bezier targets are cloth vertices; a move ends on top of the cloth it lands
    on, never inside it), holds still for ``preset.hold`` seconds and opens. Before the next grasp
    the cloth settles loosely (``preset.between_speed``), after the last one fully
    (``settings.settle_speed``).

    A settled cloth whose triangles cross each other (self-collision misses some sharp creases and
    fast flaps: about 3% of ``folds`` samples, none of 200 ``paper`` ones) is drawn again, from
    the same ``rng``, up to ``attempts`` times in all; the result says how many it took.

    Parameters
    ----------
    template : sft.Template
        A flat grid template (``grid_shape`` set), e.g. ``sft.Template.grid()``.
    rng : np.random.Generator
        Source of every random draw.
    preset : {'paper', 'folds'} or Preset
        The grasp recipe (see :mod:`sft.sim.presets`).
    settings : SimSettings, optional
        Simulation settings; default ``SimSettings()`` (or the scene's).
    scene : ClothScene, optional
        A scene built for this template to reuse (a worker builds one and loops); it is reset
        fully, so the result equals a fresh scene's.
    attempts : int
        Most draws to get a cloth that does not pass through itself (1 keeps the first).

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
    if scene is None:
        scene = ClothScene(template, settings)
    else:
        _check_scene(scene, template, settings)
    for attempt in range(1, int(attempts) + 1):
        settled, grasps = _run(scene, recipe, rng)
        verts = scene.vertices().astype(np.float32)
        crossing = len(self_intersections(verts, scene.faces))
        if crossing == 0:
            break
    return SimResult(
        verts=verts,
        settled=bool(settled),
        steps=int(scene.mj_steps),
        grasps=grasps,
        seconds=time.process_time() - t0,
        preset=recipe.name,
        intersecting=int(crossing),
        attempts=attempt,
    )
