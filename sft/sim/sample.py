"""One settled cloth sample: reset, grasp, move, release (a few times), settle.

:func:`simulate_sample` is the entry point of the dataset generator. Everything random is drawn from
the ``rng`` it is given, in a fixed order, and MuJoCo is deterministic on one thread, so the same
seed gives byte-identical vertices in any process, with a fresh scene or a reused one.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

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
        MuJoCo steps taken in all (moves and holds, with their substeps, and settling).
    grasps : list of dict
        One JSON-serialisable dict per grasp: ``vertex`` (template index), ``kind``, ``distance``,
        ``lift`` (template units), ``move_steps`` (moving and holding), ``settle_steps`` (after the
        release) and the trajectory's other draws.
    seconds : float
        CPU seconds the sample took (``time.process_time``).
    preset : str
    """

    verts: np.ndarray
    settled: bool
    steps: int
    grasps: list = field(default_factory=list)
    seconds: float = 0.0
    preset: str = ""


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


def _floor(scene: ClothScene, verts: np.ndarray, grasped: int):
    """``floor(xy)``: where a move may end, the top of the cloth near ``xy`` plus one cloth thickness.

    The vertices within a few grid spacings of the grasped one (at rest) travel with it and are left
    out; an empty neighbourhood means the table.
    """
    rest = scene.rest
    nx = scene.grid_shape[1]
    spacing = max(float(rest[1, 0] - rest[0, 0]), float(rest[nx, 1] - rest[0, 1]))
    near = np.linalg.norm(rest[:, :2] - rest[grasped, :2], axis=1) < 3.0 * spacing
    others = verts[~near]
    thickness = 2.0 * scene.settings.radius * scene.scale
    table = scene.settings.radius * scene.scale

    def floor(xy: np.ndarray) -> float:
        close = np.linalg.norm(others[:, :2] - xy, axis=1) < 1.5 * spacing
        return float(others[close, 2].max() + thickness) if close.any() else table

    return floor


def _trajectory(rng: np.random.Generator, preset: Preset, scene: ClothScene, start, verts, floor) -> Trajectory:
    kinds = sorted(preset.kinds)
    kind = kinds[int(rng.choice(len(kinds), p=[preset.kinds[k] for k in kinds]))]
    common = dict(scale=scene.scale, floor=floor, speed=preset.speed, timestep=scene.settings.timestep)
    if kind == "bezier":
        return bezier(rng, start, distance=preset.distance, lift=preset.lift, middle=preset.middle, targets=verts, **common)
    n_steps = int(rng.integers(preset.n_steps[0], preset.n_steps[1] + 1))
    return random_steps(rng, start, n_steps=n_steps, step=preset.step, lift=preset.step_lift, **common)


def simulate_sample(
    template,
    rng: np.random.Generator,
    *,
    preset: str | Preset = "paper",
    settings: SimSettings | None = None,
    scene: ClothScene | None = None,
) -> SimResult:
    """Simulate one deformed cloth: grasps from ``preset``, then settle.

    Each grasp takes a vertex (a boundary one with probability ``preset.boundary``, else any),
    moves it along a trajectory of the kind drawn from ``preset.kinds``, holds still for
    ``preset.hold`` seconds and opens; before the next grasp the cloth settles loosely
    (``preset.between_speed``), after the last one fully (``settings.settle_speed``).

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
    if scene is None:
        scene = ClothScene(template, settings)
    else:
        _check_scene(scene, template, settings)
    dt = scene.settings.timestep
    boundary = _boundary(*scene.grid_shape)

    scene.reset(rng)
    n_grasps = int(rng.integers(recipe.grasps[0], recipe.grasps[1] + 1))
    grasps, settled = [], False
    for g in range(n_grasps):
        pool = boundary if rng.random() < recipe.boundary else None
        vertex = int(pool[rng.integers(pool.size)] if pool is not None else rng.integers(scene.num_verts))
        verts = scene.vertices()
        traj = _trajectory(rng, recipe, scene, verts[vertex], verts, _floor(scene, verts, vertex))
        first = scene.mj_steps
        scene.grasp(vertex)
        for p in traj.waypoints[1:]:
            scene.move_grasp(p)
            scene.step()
        scene.step(int(round(recipe.hold / dt)))
        scene.release()
        n_move = scene.mj_steps - first
        if g + 1 < n_grasps:
            n_settle, _ = scene.settle(recipe.between_steps, speed=recipe.between_speed)
        else:
            n_settle, settled = scene.settle()
        grasps.append({"vertex": vertex, **traj.info(), "move_steps": n_move, "settle_steps": n_settle})
    return SimResult(
        verts=scene.vertices().astype(np.float32),
        settled=bool(settled),
        steps=int(scene.mj_steps),
        grasps=grasps,
        seconds=time.process_time() - t0,
        preset=recipe.name,
    )
