"""The ``optimize`` method: the report's pure optimization, refinement from the rigidly placed template."""

from __future__ import annotations

from sft.classical.rigid import estimate_rigid_icp, estimate_template
from sft.observation import Observation
from sft.refine.refine import refine
from sft.result import FitResult
from sft.template import Template

__all__ = ["estimate_optimize"]


def estimate_optimize(obs: Observation, template: Template, *, iterations: int = 300, weights: str = "default", **options) -> FitResult:
    """The report's pure optimization, started from the template rigidly aligned by ``rigid-icp``."""
    start = estimate_rigid_icp(obs, template)
    if not start:
        start = estimate_template(obs, template)
    result = refine(obs, template, start.vertices, iterations=iterations, weights=weights, **options)
    last = result.history[-1] if result.history else {}
    return FitResult(
        vertices=result.vertices, method="optimize",
        message=f"{result.iterations} iterations from {start.method}, final loss {last.get('total', float('nan')):.4g}"
        + ("" if result.used_depth else "; no valid depth: RGB and silhouette terms only"),
        info={"iterations": result.iterations, "converged": result.converged, "start": start.method,
              "history": result.history},
    )
