"""The built-in methods, registered by name with their settings classes."""

from __future__ import annotations

from sft.classical.arap import estimate_arap_icp
from sft.classical.convex import estimate_convex_sft
from sft.classical.rigid import estimate_rigid_icp, estimate_template
from sft.classical.settings import ArapSettings, ConvexSettings, RigidIcpSettings, TemplateSettings
from sft.learned.predict import DeformNetSettings, estimate_deformnet
from sft.pipeline.hybrid import HybridSettings, estimate_hybrid
from sft.pipeline.optimize import OptimizeSettings, estimate_optimize
from sft.pipeline.registry import register_method


register_method("template", settings=TemplateSettings,
                description="the flat rest template at the observed footprint's centroid and principal axes")(estimate_template)
register_method("rigid-icp", settings=RigidIcpSettings,
                description="Open3D point-to-point ICP of the template to the observed points (rectangle flips tried)")(estimate_rigid_icp)
register_method("convex-sft", settings=ConvexSettings,
                description="inextensible convex SfT (SOCP, cvxpy + Clarabel) from SIFT texture matches")(estimate_convex_sft)
register_method("arap-icp", settings=ArapSettings,
                description="ARAP-regularised non-rigid ICP to the observed depth, from convex-sft (or rigid-icp)")(estimate_arap_icp)
register_method("optimize", settings=OptimizeSettings,
                description="refinement by differentiable rendering from the rigid-ICP placed template (pure optimization)")(estimate_optimize)
register_method("deformnet", settings=DeformNetSettings,
                description="DeformNet alone: image encoders + UV Fourier features -> per-vertex displacements")(estimate_deformnet)
register_method("hybrid", settings=HybridSettings,
                description="DeformNet prediction refined by differentiable rendering (the report's hybrid)")(estimate_hybrid)
