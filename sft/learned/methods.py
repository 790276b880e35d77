"""The learned methods: ``deformnet`` (the network alone) and ``hybrid`` (its prediction refined by
differentiable rendering, report section 3)."""

from __future__ import annotations

import os
from pathlib import Path

import torch

from sft.errors import InputError
from sft.estimate import FitResult, register_method
from sft.observation import Observation
from sft.template import Template

__all__ = ["DEFAULT_CHECKPOINT", "predict", "estimate_deformnet", "estimate_hybrid"]

DEFAULT_CHECKPOINT = Path(__file__).parent / "weights" / "deformnet.pt"


# Loaded models, newest last, keyed by checkpoint file (path and mtime) and template signature.
_MODELS: dict[tuple, torch.nn.Module] = {}
_MAX_MODELS = 4


def _model_for(template: Template, checkpoint: str | os.PathLike | None):
    from sft.learned.checkpoint import load_model, template_signature

    path = Path(checkpoint) if checkpoint is not None else DEFAULT_CHECKPOINT
    if not path.is_file():
        raise InputError(f"no DeformNet weights at {path}; train some with `sft train` and pass checkpoint=PATH")
    key = (str(path), path.stat().st_mtime, tuple(sorted((k, str(v)) for k, v in template_signature(template).items())))
    if key not in _MODELS:
        if len(_MODELS) >= _MAX_MODELS:
            _MODELS.pop(next(iter(_MODELS)))
        _MODELS[key] = load_model(path, template)
    return _MODELS[key]


def predict(obs: Observation, template: Template, *, checkpoint: str | os.PathLike | None = None) -> torch.Tensor:
    """(V, 3) vertices predicted by DeformNet from one observation."""
    model = _model_for(template, checkpoint)
    with torch.no_grad():
        disp = model(obs.rgb[None].float(), obs.depth[None].float(), obs.normals[None].float())[0].float()
    if model.config.relative_to == "placement":
        from sft.learned.placement import placement

        placed, rot = placement(obs, template)
        return placed + disp @ rot.T
    return template.verts + disp


@register_method("deformnet", description="DeformNet alone: image encoders + UV Fourier features -> per-vertex displacements")
def estimate_deformnet(obs: Observation, template: Template, *, checkpoint: str | os.PathLike | None = None) -> FitResult:
    """DeformNet's prediction (the shipped weights unless ``checkpoint`` names others)."""
    try:
        verts = predict(obs, template, checkpoint=checkpoint)
    except ValueError as exc:  # no weights, another template, another image size
        return FitResult(vertices=template.verts.clone(), method="deformnet", success=False, message=str(exc))
    return FitResult(vertices=verts, method="deformnet", message="DeformNet prediction")


@register_method("hybrid", description="DeformNet prediction refined by differentiable rendering (the report's hybrid)")
def estimate_hybrid(obs: Observation, template: Template, *, checkpoint: str | os.PathLike | None = None,
                    iterations: int = 300, weights: str = "default", **options) -> FitResult:
    """DeformNet initialisation, then :func:`sft.refine.refine`. Without a network for this template
    (the shipped one is for the default 4 x 6 grid at 128 x 128) it starts from the rigid placement,
    as ``optimize`` does, and says so in its message."""
    from sft.refine import refine

    start = estimate_deformnet(obs, template, checkpoint=checkpoint)
    note = "DeformNet"
    if not start:
        # No network for this template (or image size): refine from the rigid placement instead,
        # the `optimize` method's start, and say so.
        from sft.classical.rigid import estimate_rigid_icp, estimate_template

        fallback = estimate_rigid_icp(obs, template)
        fallback = fallback if fallback else estimate_template(obs, template)
        note = f"{fallback.method} (DeformNet unavailable: {start.message})"
        start = fallback
    result = refine(obs, template, start.vertices, iterations=iterations, weights=weights, **options)
    last = result.history[-1] if result.history else {}
    return FitResult(vertices=result.vertices, method="hybrid",
                     message=f"{result.iterations} refinement iterations from {note}, final loss {last.get('total', float('nan')):.4g}",
                     info={"history": result.history, "iterations": result.iterations, "converged": result.converged,
                           "used_depth": result.used_depth})
