"""Settings of the classical methods (``template``, ``rigid-icp``, ``convex-sft``, ``arap-icp``)."""

from __future__ import annotations

from dataclasses import dataclass

from sft.settings import Settings, check_choice, check_int, check_positive

__all__ = ["TemplateSettings", "RigidIcpSettings", "ConvexSettings", "ArapSettings", "CONVEX_MODES", "ARAP_STARTS"]

CONVEX_MODES = ("auto", "rgbd", "monocular")
ARAP_STARTS = ("convex-sft", "rigid-icp")


@dataclass(frozen=True)
class TemplateSettings(Settings):
    """The ``template`` method has no settings."""


@dataclass(frozen=True)
class RigidIcpSettings(Settings):
    """Attributes: ``max_distance``, the correspondence gate (None: 0.25 of the shorter side);
    ``iterations`` of ICP per candidate placement; ``surface_points`` sampled on the template as the
    ICP source."""

    max_distance: float | None = None
    iterations: int = 50
    surface_points: int = 4000

    def _check(self) -> None:
        if self.max_distance is not None:
            check_positive("max_distance", self.max_distance)
        check_int("iterations", self.iterations, minimum=1)
        check_int("surface_points", self.surface_points, minimum=3)


@dataclass(frozen=True)
class ConvexSettings(Settings):
    """Settings of ``convex-sft``.

    Attributes:
        mode: ``'rgbd'`` (reprojection, matched depth and the dense depth term), ``'monocular'`` (RGB
            only), or ``'auto'`` (RGB-D when the observation has valid depth at enough matches).
        min_matches: fewer matches than this (after gating) and the method fails instead of guessing.
        w_reproj, w_depth, w_far, w_taut, w_anchor: weights of the reprojection, matched-depth,
            depth-maximisation, tautness and dense depth terms.
        dense_rounds: RGB-D only: re-solves, each with visible vertices anchored to their nearest
            observed points on the previous solution.
        gate: match outlier gate, as a fraction of the template's shorter side.
    """

    mode: str = "auto"
    min_matches: int = 6
    w_reproj: float = 1.0
    w_depth: float = 1.0
    w_far: float = 0.0
    w_taut: float = 10.0
    w_anchor: float = 0.1
    dense_rounds: int = 2
    gate: float = 0.25

    def _check(self) -> None:
        check_choice("mode", self.mode, CONVEX_MODES)
        check_int("min_matches", self.min_matches, minimum=1)
        for name in ("w_reproj", "w_depth", "w_far", "w_taut", "w_anchor"):
            check_positive(name, getattr(self, name), allow_zero=True)
        check_int("dense_rounds", self.dense_rounds, minimum=0)
        check_positive("gate", self.gate)


@dataclass(frozen=True)
class ArapSettings(Settings):
    """Settings of ``arap-icp``.

    Attributes:
        iterations: local/global iterations (fewer when the largest step falls below ``tol``).
        start: ``'convex-sft'`` (falling back to ``'rigid-icp'`` when it fails, e.g. too few
            matches) or ``'rigid-icp'``.
        convex: the ``convex-sft`` start's settings.
        w_data, w_cover, w_arap, w_land, w_prior, w_step: weights of the visible-vertex data term,
            the coverage term (observed points to the surface), the ARAP term, the texture
            landmarks, the pull to the start and the step damping.
        gate, landmark_gate: correspondence and landmark gates, fractions of the shorter side.
        max_cover_points: observed points used by the coverage term.
        tol: stop when the largest vertex step falls below this (shorter sides).
    """

    iterations: int = 15
    start: str = "convex-sft"
    convex: ConvexSettings = ConvexSettings()
    w_data: float = 1.0
    w_cover: float = 1.0
    w_arap: float = 1.0
    w_land: float = 1.0
    w_prior: float = 0.01
    gate: float = 0.25
    landmark_gate: float = 0.1
    max_cover_points: int = 1500
    w_step: float = 0.1
    tol: float = 1e-4

    def _check(self) -> None:
        check_int("iterations", self.iterations, minimum=1)
        check_choice("start", self.start, ARAP_STARTS)
        for name in ("w_data", "w_cover", "w_arap", "w_land", "w_prior", "w_step", "tol"):
            check_positive(name, getattr(self, name), allow_zero=True)
        check_positive("gate", self.gate)
        check_positive("landmark_gate", self.landmark_gate)
        check_int("max_cover_points", self.max_cover_points, minimum=1)

    def icp_options(self) -> dict:
        """The keyword arguments of :func:`sft.classical.arap.arap_icp`."""
        skip = {"iterations", "start", "convex"}
        return {k: v for k, v in self.to_dict().items() if k not in skip} | {"iterations": self.iterations}
