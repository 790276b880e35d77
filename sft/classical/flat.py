"""The ``template`` baseline: the rest template lying flat on the table, where it was made."""

from __future__ import annotations

from sft.estimate import FitResult, register_method
from sft.observation import Observation
from sft.template import Template

__all__ = ["estimate_template"]


@register_method("template", description="the rest template lying flat on the table (a lower bound to beat)")
def estimate_template(obs: Observation, template: Template) -> FitResult:
    """Return the template's rest vertices unchanged; it ignores the observation by design."""
    return FitResult(vertices=template.verts.clone(), method="template", message="rest template")
