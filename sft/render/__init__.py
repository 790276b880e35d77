"""Renderers: ``raycast`` (exact, Open3D, the ground truth) and the shared shading model."""

from sft.render.raycast import RenderOutput, raycast, render_template
from sft.render.shading import DEFAULT_AMBIENT, DEFAULT_LIGHT, lambert

__all__ = ["RenderOutput", "raycast", "render_template", "lambert", "DEFAULT_LIGHT", "DEFAULT_AMBIENT"]
