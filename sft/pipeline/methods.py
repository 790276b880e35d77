"""The built-in methods, registered by name with their settings classes."""

from __future__ import annotations

from sft.classical.arap import estimate_arap_icp
from sft.classical.convex import estimate_convex_sft
from sft.classical.rigid import estimate_rigid_icp, estimate_template
from sft.classical.settings import ArapSettings, ConvexSettings, RigidIcpSettings, TemplateSettings
from sft.learned.predict import DeformNetSettings, estimate_deformnet
from sft.pipeline.hybrid import SPEED_PRESETS, HybridSettings, estimate_hybrid
from sft.pipeline.optimize import OptimizeSettings, estimate_optimize
from sft.pipeline.registry import register_method


_BUILTINS = (
    ("template", estimate_template, TemplateSettings,
     "the flat rest template at the observed footprint's centroid and principal axes"),
    ("rigid-icp", estimate_rigid_icp, RigidIcpSettings,
     "Open3D point-to-point ICP of the template to the observed points (rectangle flips tried)"),
    ("convex-sft", estimate_convex_sft, ConvexSettings,
     "inextensible convex SfT (SOCP, cvxpy + Clarabel) from SIFT texture matches"),
    ("arap-icp", estimate_arap_icp, ArapSettings,
     "ARAP-regularised non-rigid ICP to the observed depth, from convex-sft (or rigid-icp)"),
    ("optimize", estimate_optimize, OptimizeSettings,
     "refinement by differentiable rendering from the rigid-ICP placed template (pure optimization)"),
    ("deformnet", estimate_deformnet, DeformNetSettings,
     "DeformNet alone: image encoders + UV Fourier features -> per-vertex displacements"),
    ("hybrid", estimate_hybrid, HybridSettings,
     "DeformNet prediction refined by differentiable rendering (the report's hybrid)"),
)

_NEEDS_COLOUR = ("convex-sft",)  # the others run on a depth-only observation, without their colour terms

for _name, _estimate, _settings, _description in _BUILTINS:
    register_method(_name, settings=_settings, description=_description, needs_colour=_name in _NEEDS_COLOUR,
                    speeds=SPEED_PRESETS if _name == "hybrid" else None)(_estimate)
