"""The ``optimize`` method: the report's pure optimization, refinement from the rigidly placed template."""

from __future__ import annotations

from dataclasses import dataclass

from sft.classical.rigid import estimate_rigid_icp, estimate_template
from sft.observation import Observation
from sft.refine.refine import RefineSettings, refine
from sft.result import FitResult
from sft.settings import Settings
from sft.template import Template

__all__ = ["OptimizeSettings", "estimate_optimize"]


@dataclass(frozen=True)
class OptimizeSettings(Settings):
    """Attributes: ``refine``, the refinement's settings (300 steps, the ``'default'`` weights)."""

    refine: RefineSettings = RefineSettings(iterations=300, weights="default")


def estimate_optimize(obs: Observation, template: Template, settings: OptimizeSettings | None = None) -> FitResult:
    """The report's pure optimization, started from the template rigidly aligned by ``rigid-icp``
    (the flat placement when ICP fails)."""
    settings = OptimizeSettings() if settings is None else settings
    start = estimate_rigid_icp(obs, template)
    if not start:
        start = estimate_template(obs, template)
    result = refine(obs, template, start.vertices, settings.refine)
    last = result.history[-1] if result.history else {}
    return FitResult(
        vertices=result.vertices, method="optimize",
        message=f"{result.iterations} iterations from {start.method}, final loss {last.get('total', float('nan')):.4g}"
        + ("" if result.used_depth else "; no valid depth: RGB and silhouette terms only")
        + ("" if result.used_colour else "; depth only: no colour terms"),
        info={"iterations": result.iterations, "converged": result.converged, "start": start.method,
              "history": result.history},
    )
