"""The settings of the cloth simulation (:class:`SimSettings`), tuned for the report's 4 x 6 cloth.

Every length is for a cloth whose shorter side is :data:`REFERENCE_SIDE`; :class:`~sft.sim.scene.ClothScene`
simulates a template of another size in that reference frame and scales the results back, so
one set of settings serves every size.
"""

from __future__ import annotations

from sft.errors import InputError

import dataclasses
from dataclasses import dataclass

import numpy as np

__all__ = ["REFERENCE_SIDE", "SimSettings"]

#: The shorter side of the cloth the settings are tuned for (the report's 4 x 6 cloth).
REFERENCE_SIDE = 4.0

_SOLVERS = {"CG", "Newton"}
_CONES = {"pyramidal", "elliptic"}
_SELFCOLLIDE = {"none", "narrow", "bvh", "sap", "auto"}


@dataclass(frozen=True)
class SimSettings:
    """Every knob of the cloth simulation, for a cloth whose shorter side is 4 (see the module docstring).

    The integrator is always MuJoCo's ``discrete`` one: ``implicit`` and ``implicitfast`` fail with
    flex elasticity, and explicit Euler would need far shorter steps for this membrane stiffness
    (its highest frequency bounds the stable step).

    Attributes
    ----------
    timestep : float
        Simulation step in seconds while the gripper moves (and the shortest settling step).
    radius : float
        Flex radius: the collision half-thickness of the cloth.
    young, poisson, thickness : float
        Saint Venant-Kirchhoff shell: Young's modulus, Poisson's ratio and shell thickness. Bending
        stiffness grows with ``thickness**3``; a thick cloth slides as a plate and does not fold.
    mass : float
        Total cloth mass, shared equally by the vertices. Scaling ``mass`` and ``young`` together
        changes nothing (contacts and gravity act on accelerations).
    elastic_damping : float
        Rayleigh damping of the elasticity (seconds): damps deformation, not rigid motion.
    drag : float
        Velocity damping rate in 1/s while grasping, ``v *= exp(-drag * dt)`` each step (still air).
    settle_drag : float
        The same once the gripper has opened: damps what is left of the motion, so the cloth comes
        to rest sooner.
    friction : float
        Sliding friction of the cloth on the table and on itself.
    cone : {'elliptic', 'pyramidal'}
        Friction cone.
    impratio : float
        Ratio of frictional to normal constraint impedance (elliptic cones only).
    gravity : float
        Magnitude of gravity, pointing down -z.
    solver : {'CG', 'Newton'}
        Constraint solver (PGS is not supported with flexes under the discrete integrator).
    iterations, ls_iterations : int
        Solver and line-search iteration caps.
    tolerance, ls_tolerance : float
        Solver and line-search early-termination tolerances.
    selfcollide : {'auto', 'sap', 'bvh', 'narrow', 'none'}
        Midphase of the cloth's self-collision; 'none' lets the cloth pass through itself.
    contact_solref : (float, float)
        Contact ``(timeconst, dampratio)``.
    contact_solimp : (float, float, float, float, float)
        Contact impedance ``(dmin, dmax, width, midpoint, power)``.
    grasp_solref : (float, float)
        ``(timeconst, dampratio)`` of the gripper's connect constraints: a compliant pinch.
    grasp_radius : float
        The gripper holds every vertex within this rest distance of the grasped one.
    grasp_press : float
        The gripper's target never goes more than this below the grasped vertex (a compliant
        gripper that stops when the cloth below resists).
    height_noise : float
        Flat starts get uniform [0, height_noise] seeded height noise so they can buckle.
    settle_speed : float
        Settled when the ``settle_quantile`` of the vertex speeds is below this (length per second)
        for ``settle_window`` consecutive steps.
    settle_quantile : float
        1 uses the fastest vertex; 0.99 ignores the 1% fastest (a few vertices at a crease can
        jitter long after the rest has stopped).
    settle_window : int
        See ``settle_speed``.
    max_settle_steps : int
        Cap on the settling steps after the last release.
    settle_timestep : float
        Longest step while settling. Settling steps adapt, ``dt = courant * radius / max speed``
        clipped to ``[timestep, settle_timestep]``: no vertex moves more than ``courant`` radii a
        step, so a falling layer does not tunnel through another, while a cloth that has nearly come
        to rest takes long steps.
    courant : float
        See ``settle_timestep``.

    Notes
    -----
    Why these values:

    - Cost. Elasticity dominates the cost of a step, and in contact-rich steps CG runs to its
      iteration cap whatever the stiffness, mass, cone, solimp or tolerances; Newton converges in
      a few iterations but each of its steps costs several CG steps; PGS is refused with flexes.
      So the budget goes to few steps, not to cheap ones.
    - CG iterations. Friction needs a converged solve: with too few iterations the cloth keeps
      sliding after release and its wrinkles relax flat.
    - Friction. MuJoCo's soft friction creeps: with a low friction and pyramidal cones, wrinkles
      and low folds relax flat soon after release, whatever the solver. Elliptic cones with a high
      ``impratio`` hold them at no extra cost; a higher friction with pyramidal cones holds them
      too but pushes vertices through the table.
    - Time step. The discrete integrator stays stable at long steps, but contacts soften with the
      step (MuJoCo keeps their time constant above two steps): long steps throughout lose folds.
      Long steps are taken only while settling, up to ``settle_timestep``: longer ones let piles
      sink into the table.
    - Grasp. A stiff single-vertex grasp lets the triangles around the pulled vertex cross; a soft
      one loses the grip under friction. A moderately compliant grasp of a small patch does
      neither. A gripper pressing a carried pile down squeezes vertices through the table;
      ``grasp_press`` stops it.
    - Radius. A thinner cloth lets sharp creases cross themselves.
    - Settling. Stricter criteria cost many more steps for little: a few vertices at a crease
      jitter long after the rest has stopped, and a settled cloth still creeps slowly.
    - ``selfcollide`` 'auto' picks 'sap' for a 2D flex.
    """

    timestep: float = 0.016
    radius: float = 0.03
    young: float = 1e7
    poisson: float = 0.2
    thickness: float = 1e-3
    mass: float = 1.0
    elastic_damping: float = 0.0
    drag: float = 0.0
    settle_drag: float = 2.0
    friction: float = 1.0
    cone: str = "elliptic"
    impratio: float = 100.0
    gravity: float = 9.81
    solver: str = "CG"
    iterations: int = 100
    ls_iterations: int = 50
    tolerance: float = 1e-8
    ls_tolerance: float = 0.01
    selfcollide: str = "auto"
    contact_solref: tuple[float, float] = (0.02, 1.0)
    contact_solimp: tuple[float, float, float, float, float] = (0.9, 0.95, 0.001, 0.5, 2.0)
    grasp_solref: tuple[float, float] = (0.05, 1.0)
    grasp_radius: float = 0.21
    grasp_press: float = 0.1
    height_noise: float = 0.002
    settle_speed: float = 0.1
    settle_quantile: float = 0.98
    settle_window: int = 5
    max_settle_steps: int = 400
    settle_timestep: float = 0.032
    courant: float = 1.0

    def __post_init__(self) -> None:
        positive = (
            "timestep", "radius", "young", "thickness", "mass", "impratio", "gravity", "tolerance",
            "ls_tolerance", "settle_speed", "settle_timestep", "courant",
        )  # fmt: skip
        for name in positive:
            _check_number(self, name, lambda v: v > 0, "a positive number")
        for name in ("elastic_damping", "drag", "settle_drag", "friction", "height_noise", "grasp_radius", "grasp_press"):
            _check_number(self, name, lambda v: v >= 0, "a non-negative number")
        _check_number(self, "poisson", lambda v: 0 <= v < 0.5, "a number in [0, 0.5)")
        _check_number(self, "settle_quantile", lambda v: 0 < v <= 1, "a number in (0, 1]")
        for name in ("iterations", "ls_iterations", "settle_window", "max_settle_steps"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise InputError(f"SimSettings.{name} must be an integer >= 1, got {value!r}")
        if self.settle_timestep < self.timestep:
            raise InputError(f"SimSettings.settle_timestep ({self.settle_timestep}) must be >= timestep ({self.timestep})")
        for name, choices in (("solver", _SOLVERS), ("cone", _CONES), ("selfcollide", _SELFCOLLIDE)):
            if getattr(self, name) not in choices:
                raise InputError(f"SimSettings.{name} must be one of {sorted(choices)}, got {getattr(self, name)!r}")
        for name, size in (("contact_solref", 2), ("grasp_solref", 2), ("contact_solimp", 5)):
            value = getattr(self, name)
            try:
                ok = len(value) == size and all(np.isfinite(float(v)) and float(v) > 0 for v in value)
            except (TypeError, ValueError):
                ok = False
            if not ok:
                raise InputError(f"SimSettings.{name} must be {size} positive numbers, got {value!r}")

    def replace(self, **changes) -> SimSettings:
        """A copy with some fields changed (``dataclasses.replace``)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        """The settings as a JSON-serialisable dict."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()}


def _check_number(settings: SimSettings, name: str, ok, what: str) -> None:
    value = getattr(settings, name)
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise TypeError(f"SimSettings.{name} must be {what}, got {type(value).__name__}")
    if not (np.isfinite(value) and ok(value)):
        raise InputError(f"SimSettings.{name} must be {what}, got {value!r}")
