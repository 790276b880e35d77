"""A MuJoCo cloth scene: the template's grid as a flex on a table, and a gripper that pinches it.

Geometry. The cloth is a 2D ``flexcomp`` grid with one flex vertex per template vertex, so the
simulated vertices map one-to-one onto the template's. The table is the plane z = 0 (with
friction); the cloth's vertices are spheres of radius ``r`` (the flex radius), so a cloth at rest
has its mid-surface at z = r. Positions are reported as simulated (mid-surface), table at z = 0.

Units. Every length in :class:`SimSettings` is for the report's cloth, whose shorter side is 4
(one unit is treated like one metre: gravity 9.81, times in seconds). A template of another size is
simulated in that reference frame, its coordinates divided by ``s = template.shorter_side / 4``, and
the results are multiplied back by ``s``; so a 0.4 x 0.6 template folds exactly like the 4 x 6 one,
scaled, and one set of tuned settings serves every size. :meth:`ClothScene.vertices`,
:meth:`ClothScene.move_grasp` and the trajectories are in template units.

Vertex order. MuJoCo's grid puts flex vertex ``k = i * ny + j`` at column ``i``, row ``j`` (y
fastest); the template's vertex is ``t = j * nx + i``. ``ClothScene.perm[t]`` is the flex index of
template vertex ``t``.

Grasping. A mocap body (the gripper) is tied to the vertex bodies of a small patch around the
grasped vertex (those within ``grasp_radius`` at rest) by ``connect`` equalities, switched on and off
at run time. :meth:`ClothScene.grasp` points each equality at one patch vertex, sets its anchor to
that vertex's offset from the gripper and zeroes the offset in the vertex's frame (the compile-time
offset would pull the vertex towards a stale point), and :meth:`ClothScene.move_grasp` moves the
mocap body, which carries the patch along. Pinching a patch rather than a single vertex keeps the
cloth from folding to a point at the gripper, where the triangles around a lone pulled vertex tend
to cross.

Drops. :meth:`ClothScene.place` starts the cloth from any pose (a cloth held up in the air) and
:meth:`ClothScene.fall` steps a falling cloth with steps bounded by the motion relative to the
cloth and to the table, far fewer than the settling steps would take.

The settings (:class:`~sft.sim.settings.SimSettings`, imported here too) live in
:mod:`sft.sim.settings`, with the reasons for their defaults.
"""

from __future__ import annotations

import mujoco
import numpy as np

from sft.errors import InputError
from sft.sim.settings import REFERENCE_SIDE, SimSettings

__all__ = ["REFERENCE_SIDE", "SimSettings", "ClothScene"]


def _grid_layout(template) -> tuple[int, int, float, float, float, float]:
    """``(nx, ny, dx, dy, cx, cy)`` of a template whose rest shape is a flat, axis-aligned grid on z = 0."""
    grid_shape = getattr(template, "grid_shape", None)
    if grid_shape is None:
        raise InputError(
            "the template is not a vertex grid (template.grid_shape is None); the cloth simulator needs a grid "
            "template such as sft.Template.grid(...) so that flex vertices map one-to-one onto template vertices"
        )
    ny, nx = grid_shape
    verts = template.verts.detach().cpu().double().numpy()
    if verts.shape != (nx * ny, 3):
        raise InputError(f"template.grid_shape {grid_shape} does not match its {verts.shape[0]} vertices")
    grid = verts.reshape(ny, nx, 3)
    dx = (grid[0, -1, 0] - grid[0, 0, 0]) / (nx - 1)
    dy = (grid[-1, 0, 1] - grid[0, 0, 1]) / (ny - 1)
    if not (dx > 0 and dy > 0):
        raise InputError("the template grid must have x growing with the column and y with the row (like Template.grid)")
    cx = 0.5 * (grid[0, 0, 0] + grid[0, -1, 0])
    cy = 0.5 * (grid[0, 0, 1] + grid[-1, 0, 1])
    i, j = np.meshgrid(np.arange(nx), np.arange(ny))
    expected = np.stack([cx + (i - 0.5 * (nx - 1)) * dx, cy + (j - 0.5 * (ny - 1)) * dy, np.zeros(i.shape)], -1)
    if np.abs(grid - expected).max() > 1e-4 * min(dx, dy):
        raise InputError(
            "the template's rest shape is not a flat, regular, axis-aligned grid on z = 0; the cloth simulator "
            "starts from such a grid (as sft.Template.grid makes)"
        )
    return nx, ny, float(dx), float(dy), float(cx), float(cy)


def _fmt(*values: float) -> str:
    return " ".join(repr(float(v)) for v in values)


class ClothScene:
    """The cloth of a grid template on a table, with one gripper.

    Parameters
    ----------
    template : sft.Template
        A grid template (``grid_shape`` set) whose rest shape is flat on z = 0, as
        ``sft.Template.grid`` makes. Spacing may differ in x and y.
    settings : SimSettings, optional
        Simulation settings for the reference cloth (shorter side 4); default ``SimSettings()``.

    Attributes
    ----------
    model, data : mujoco.MjModel, mujoco.MjData
    xml : str
        The MJCF the model was compiled from (reference units).
    settings : SimSettings
    scale : float
        ``template.shorter_side / 4``: template units per reference unit.
    grid_shape : (int, int)
        ``(ny, nx)``.
    perm : np.ndarray
        (V,) int64, the flex vertex index of each template vertex.
    rest : np.ndarray
        (V, 3) float64 template rest positions (template units, z = 0).
    faces : np.ndarray
        (F, 3) int64 template triangles.
    grasped : int or None
        The grasped template vertex, if the gripper is closed.
    mj_steps : int
        MuJoCo steps taken since the last reset.

    Raises
    ------
    ValueError
        The template is not a grid, or not a flat axis-aligned one.

    Examples
    --------
    >>> scene = ClothScene(sft.Template.grid(1.0, 1.4, 6, 8))  # doctest: +SKIP
    >>> scene.reset(np.random.default_rng(0)); scene.grasp(0)  # doctest: +SKIP
    >>> scene.move_grasp(scene.vertices()[0] + [0.0, 0.0, 0.2]); scene.step(20)  # doctest: +SKIP
    >>> scene.release(); steps, settled = scene.settle()  # doctest: +SKIP
    """

    def __init__(self, template, settings: SimSettings | None = None) -> None:
        if settings is None:
            settings = SimSettings()
        if not isinstance(settings, SimSettings):
            raise TypeError(f"settings must be a SimSettings, got {type(settings).__name__}")
        nx, ny, dx, dy, cx, cy = _grid_layout(template)
        self.settings = settings
        self.grid_shape = (ny, nx)
        self.num_verts = nx * ny
        self.scale = float(template.shorter_side) / REFERENCE_SIDE
        self.rest = template.verts.detach().cpu().double().numpy().copy()
        self.faces = template.faces.detach().cpu().numpy().astype(np.int64)
        rest_ref = self.rest / self.scale
        # The patch held by the gripper: offsets (in grid steps) within grasp_radius of a vertex.
        di, dj = np.meshgrid(np.arange(-nx + 1, nx), np.arange(-ny + 1, ny))
        inside = np.hypot(di * dx / self.scale, dj * dy / self.scale) <= settings.grasp_radius + 1e-9
        self._patch_offsets = np.stack([dj[inside], di[inside]], axis=1)  # (P, 2) row, column offsets
        self.xml = self._mjcf(nx, ny, dx / self.scale, dy / self.scale, cx / self.scale, cy / self.scale)
        self.model = mujoco.MjModel.from_xml_string(self.xml)
        self.data = mujoco.MjData(self.model)
        m = self.model
        # Template t = j*nx + i is flex vertex i*ny + j (MuJoCo's grid runs y fastest).
        self.perm = np.arange(nx * ny).reshape(nx, ny).T.ravel().astype(np.int64)
        flex_bodies = m.flex_vertbodyid[m.flex_vertadr[0] : m.flex_vertadr[0] + m.flex_vertnum[0]]
        self._bodies = np.asarray(flex_bodies, dtype=np.int64)[self.perm]  # template order
        if np.any(m.body_jntnum[self._bodies] != 3):
            raise RuntimeError("every flex vertex body was expected to have three slide joints")
        jnt = m.body_jntadr[self._bodies]
        # Each vertex body has slide joints x, y, z: its qpos is the offset from the body's rest position.
        self._qadr = m.jnt_qposadr[jnt][:, None] + np.arange(3)
        self._vadr = m.jnt_dofadr[jnt][:, None] + np.arange(3)
        self._body_pos = m.body_pos[self._bodies].copy()
        if np.abs(self._body_pos[:, :2] - rest_ref[:, :2]).max() > 1e-6 * REFERENCE_SIDE:
            raise RuntimeError("MuJoCo's grid vertex order differs from the expected one (y fastest)")
        self._mocap = int(m.body_mocapid[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "gripper")])
        self._eqs = np.array(
            [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_EQUALITY, f"grasp{k}") for k in range(len(self._patch_offsets))]
        )
        self._eq_obj2id0 = m.eq_obj2id[self._eqs].copy()
        self._eq_data0 = m.eq_data[self._eqs].copy()
        self._drag = settings.drag
        self.grasped: int | None = None
        self._patch: np.ndarray = np.zeros(0, dtype=np.int64)
        self.mj_steps = 0
        # Called as on_step(scene) after every step (a sequence recorder); it must not change the state.
        self.on_step = None

    # ----------------------------------------------------------------- model
    def _mjcf(self, nx: int, ny: int, dx: float, dy: float, cx: float, cy: float) -> str:
        s = self.settings
        connects = "\n".join(
            f'    <connect name="grasp{k}" body1="gripper" body2="cloth_0" anchor="0 0 0" active="false" '
            f'solref="{_fmt(*s.grasp_solref)}"/>'
            for k in range(len(self._patch_offsets))
        )
        return f"""<mujoco model="sft_cloth">
  <option timestep="{s.timestep!r}" integrator="discrete" solver="{s.solver}" cone="{s.cone}"
          iterations="{s.iterations}" ls_iterations="{s.ls_iterations}" tolerance="{s.tolerance!r}"
          ls_tolerance="{s.ls_tolerance!r}" impratio="{s.impratio!r}" gravity="0 0 {-s.gravity!r}"/>
  <worldbody>
    <geom name="table" type="plane" size="0 0 1" friction="{s.friction!r}" condim="3"
          solref="{_fmt(*s.contact_solref)}" solimp="{_fmt(*s.contact_solimp)}"/>
    <body name="gripper" mocap="true" pos="0 0 -1"/>
    <flexcomp name="cloth" type="grid" dim="2" count="{nx} {ny} 1" spacing="{_fmt(dx, dy, min(dx, dy))}"
              pos="{_fmt(cx, cy, s.radius)}" radius="{s.radius!r}" mass="{s.mass!r}">
      <elasticity young="{s.young!r}" poisson="{s.poisson!r}" thickness="{s.thickness!r}"
                  damping="{s.elastic_damping!r}" elastic2d="both"/>
      <contact selfcollide="{s.selfcollide}" friction="{s.friction!r}" condim="3"
               solref="{_fmt(*s.contact_solref)}" solimp="{_fmt(*s.contact_solimp)}"/>
    </flexcomp>
  </worldbody>
  <equality>
{connects}
  </equality>
</mujoco>
"""

    # ----------------------------------------------------------------- state
    def reset(self, rng: np.random.Generator) -> None:
        """Flat cloth at rest with seeded height noise; gripper open; time and warm start cleared.

        Everything a previous sample touched is restored (also the equality targets and the
        timestep in the model), so a reused scene gives the same result as a fresh one.

        Parameters
        ----------
        rng : np.random.Generator
            Draws the (V,) height noise in [0, height_noise] (reference units).
        """
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        m, d = self.model, self.data
        m.eq_obj2id[self._eqs] = self._eq_obj2id0
        m.eq_data[self._eqs] = self._eq_data0
        m.opt.timestep = self.settings.timestep
        mujoco.mj_resetData(m, d)  # qpos0, zero qvel, mocap at rest, eq_active0 (off), time 0, no warm start
        d.qpos[self._qadr[:, 2]] = rng.uniform(0.0, self.settings.height_noise, size=self.num_verts)
        self.grasped = None
        self._patch = np.zeros(0, dtype=np.int64)
        self._drag = self.settings.drag
        self.mj_steps = 0
        mujoco.mj_forward(m, d)

    def place(self, verts) -> None:
        """Put the cloth at ``verts`` (V, 3), template units and order, at rest; the gripper opens
        (the drag is ``settings.drag`` until the next :meth:`release`).

        A start other than the flat one (a cloth held up in the air for a drop). The vertices are
        moved as they are: a pose far from an isometry of the rest shape starts strained.
        """
        verts = np.asarray(verts, dtype=np.float64)
        if verts.shape != (self.num_verts, 3) or not np.all(np.isfinite(verts)):
            raise ValueError(f"verts must be finite with shape ({self.num_verts}, 3), got {verts.shape}")
        m, d = self.model, self.data
        d.eq_active[self._eqs] = 0
        self.grasped = None
        self._patch = np.zeros(0, dtype=np.int64)
        self._drag = self.settings.drag
        d.qpos[self._qadr] = verts / self.scale - self._body_pos
        d.qvel[:] = 0.0
        d.mocap_pos[self._mocap] = (0.0, 0.0, -1.0)
        mujoco.mj_forward(m, d)

    def vertices(self) -> np.ndarray:
        """(V, 3) float64 vertex positions, template order and template units."""
        return (self._body_pos + self.data.qpos[self._qadr]) * self.scale

    def speeds(self) -> np.ndarray:
        """(V,) float64 vertex speeds, template units per second."""
        return np.linalg.norm(self.data.qvel[self._vadr], axis=1) * self.scale

    # ----------------------------------------------------------------- gripper
    def patch(self, index: int) -> np.ndarray:
        """(P,) int64 template vertices the gripper holds when it grasps vertex ``index``."""
        index = self._check_index(index)
        ny, nx = self.grid_shape
        j, i = divmod(index, nx)
        jj, ii = j + self._patch_offsets[:, 0], i + self._patch_offsets[:, 1]
        ok = (jj >= 0) & (jj < ny) & (ii >= 0) & (ii < nx)
        return (jj[ok] * nx + ii[ok]).astype(np.int64)

    def _check_index(self, index) -> int:
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)):
            raise TypeError(f"vertex index must be an integer, got {type(index).__name__}")
        if not 0 <= index < self.num_verts:
            raise ValueError(f"vertex index must lie in [0, {self.num_verts}), got {index}")
        return int(index)

    def grasp(self, index: int) -> None:
        """Close the gripper on template vertex ``index`` (and its patch) where they are now."""
        patch = self.patch(index)
        m, d = self.model, self.data
        if self.grasped is not None:
            self.release()
        pos = self._body_pos + d.qpos[self._qadr]  # reference units
        centre = pos[int(index)]
        d.mocap_pos[self._mocap] = centre
        d.mocap_quat[self._mocap] = (1.0, 0.0, 0.0, 0.0)
        eqs = self._eqs[: len(patch)]
        m.eq_obj2id[eqs] = self._bodies[patch]
        m.eq_data[eqs, :6] = 0.0
        # Anchor = the vertex's offset from the gripper (gripper frame); the vertex end at its body origin.
        m.eq_data[eqs, 0:3] = pos[patch] - centre
        d.eq_active[eqs] = 1
        self.grasped = int(index)
        self._patch = patch
        self._drag = self.settings.drag

    def move_grasp(self, pos) -> None:
        """Move the gripper (the grasped vertex's target) to ``pos`` (3,), template units.

        The gripper presses down at most ``grasp_press`` below the grasped vertex: when the cloth
        under it resists (a pile carried along, the table), it stops going down rather than
        squeezing the layers through each other or through the table.
        """
        if self.grasped is None:
            raise RuntimeError("move_grasp needs a closed gripper; call grasp(index) first")
        pos = np.asarray(pos, dtype=np.float64)
        if pos.shape != (3,) or not np.all(np.isfinite(pos)):
            raise ValueError(f"pos must be a finite (3,) position, got shape {pos.shape}")
        target = pos / self.scale
        z = self._body_pos[self.grasped, 2] + self.data.qpos[self._qadr[self.grasped, 2]]
        target[2] = max(target[2], z - self.settings.grasp_press)
        self.data.mocap_pos[self._mocap] = target

    def release(self) -> None:
        """Open the gripper; from now on the drag is ``settle_drag``."""
        self.data.eq_active[self._eqs] = 0
        self.grasped = None
        self._patch = np.zeros(0, dtype=np.int64)
        self._drag = self.settings.settle_drag

    # ----------------------------------------------------------------- time
    def step(self, n: int = 1) -> None:
        """Advance ``n`` steps of ``settings.timestep``."""
        self.model.opt.timestep = self.settings.timestep
        for _ in range(int(n)):
            self._step()

    def _step(self) -> None:
        m, d = self.model, self.data
        mujoco.mj_step(m, d)
        self.mj_steps += 1
        if self._drag > 0.0:
            d.qvel *= np.exp(-self._drag * m.opt.timestep)
        if self.on_step is not None:
            self.on_step(self)

    def _speed_sq(self) -> np.ndarray:
        v = self.data.qvel[self._vadr]
        return np.einsum("ij,ij->i", v, v)

    def fall(self, max_steps: int, *, min_timestep: float, drag: float | None = None) -> tuple[int, bool]:
        """Step a cloth falling through the air until it has landed, or a cap.

        Settling steps bound each vertex's motion by ``courant`` radii, which a whole cloth in free
        fall would spend hundreds of steps on. A falling cloth only needs its parts not to pass
        through each other or through the table, so here a step is

            dt = clip(min(dt_rel, dt_table), min_timestep, longest)
            dt_rel = courant * r / max_i |v_i - mean(v)|
            dt_table = min over descending i of max(courant * r, z_i - r) / -vz_i

        (reference units): no vertex moves more than ``courant`` radii relative to the cloth's mean
        motion, nor more than ``courant`` radii into the table. ``longest`` is ``settle_timestep``
        in the air and ``timestep`` once the cloth has touched the table (contacts soften with
        longer steps, and a landing pile sinks into the table). The fall goes on while the pile it
        lands in collapses, and ends once the cloth has touched the table and the
        ``settle_quantile`` of the vertex speeds would move under half of ``courant`` radii in a
        ``timestep``, for ``settle_window`` steps in a row (from there :meth:`settle` takes over,
        whose steps are never shorter than ``timestep``).

        Parameters
        ----------
        max_steps : int
            Cap on the steps.
        min_timestep : float
            Shortest step, seconds (at most ``settings.timestep``).
        drag : float, optional
            Velocity damping rate (1/s) while falling, the still air that a cloth falls through
            (terminal speed ``gravity / drag``); default the current one (``settle_drag`` once
            released). The drag afterwards is as before.

        Returns
        -------
        steps : int
            Steps taken.
        landed : bool
            False when the cap ran out first.
        """
        s = self.settings
        if not (0.0 < float(min_timestep) <= s.timestep):
            raise ValueError(f"min_timestep must lie in (0, settings.timestep={s.timestep}], got {min_timestep!r}")
        if drag is not None and not (np.isfinite(drag) and drag >= 0):
            raise ValueError(f"drag must be a non-negative number, got {drag!r}")
        m, d = self.model, self.data
        reach = s.courant * s.radius
        slow_sq = (0.5 * reach / s.timestep) ** 2
        k = min(self.num_verts - 1, max(0, int(np.ceil(s.settle_quantile * self.num_verts)) - 1))
        touched, calm = False, 0
        before = self._drag
        if drag is not None:
            self._drag = float(drag)
        try:
            for n in range(1, int(max_steps) + 1):
                v = d.qvel[self._vadr]
                dv = v - v.mean(0)
                rel = float(np.sqrt(np.einsum("ij,ij->i", dv, dv).max()))
                dt = reach / max(rel, 1e-12)
                down = v[:, 2] < 0.0
                if down.any():
                    gap = self._body_pos[down, 2] + d.qpos[self._qadr[down, 2]] - s.radius
                    dt = min(dt, float((np.maximum(reach, gap) / -v[down, 2]).min()))
                m.opt.timestep = min(s.timestep if touched else s.settle_timestep, max(float(min_timestep), dt))
                self._step()
                z = self._body_pos[:, 2] + d.qpos[self._qadr[:, 2]]
                touched = touched or bool(z.min() < s.radius + reach)
                calm = calm + 1 if touched and np.partition(self._speed_sq(), k)[k] < slow_sq else 0
                if calm >= s.settle_window:
                    return n, True
            return int(max_steps), False
        finally:
            m.opt.timestep = s.timestep
            self._drag = before

    def settle(
        self, max_steps: int | None = None, *, speed: float | None = None, max_timestep: float | None = None
    ) -> tuple[int, bool]:
        """Step until the cloth comes to rest (see ``SimSettings.settle_speed``), or a cap.

        Steps adapt to the fastest vertex (see ``SimSettings.settle_timestep``).

        Parameters
        ----------
        max_steps : int, optional
            Cap on the steps (default ``settings.max_settle_steps``).
        speed : float, optional
            The speed threshold, template units per second (default ``settings.settle_speed``,
            scaled to the template).
        max_timestep : float, optional
            Longest step, seconds (default ``settings.settle_timestep``; at least ``timestep``): a
            tall pile sinks into the table under longer steps.

        Returns
        -------
        steps : int
            Steps taken.
        settled : bool
            False when the cap ran out first.
        """
        s = self.settings
        cap = s.max_settle_steps if max_steps is None else int(max_steps)
        limit_sq = (s.settle_speed if speed is None else float(speed) / self.scale) ** 2
        longest = s.settle_timestep if max_timestep is None else float(max_timestep)
        if not longest >= s.timestep:
            raise ValueError(f"max_timestep must be at least settings.timestep={s.timestep}, got {max_timestep!r}")
        k = min(self.num_verts - 1, max(0, int(np.ceil(s.settle_quantile * self.num_verts)) - 1))
        m = self.model
        calm = 0
        fastest = float(np.sqrt(self._speed_sq().max()))
        try:
            for n in range(1, cap + 1):
                dt = s.courant * s.radius / max(fastest, 1e-12)
                m.opt.timestep = min(longest, max(s.timestep, dt))
                self._step()
                sq = self._speed_sq()
                fastest = float(np.sqrt(sq.max()))
                calm = calm + 1 if np.partition(sq, k)[k] < limit_sq else 0
                if calm >= s.settle_window:
                    return n, True
            return cap, False
        finally:
            m.opt.timestep = s.timestep
