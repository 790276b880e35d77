"""DeformNet inference: the shipped or a given checkpoint's prediction for one observation (the
``deformnet`` method)."""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass, replace
from pathlib import Path

import torch

from sft.errors import InputError
from sft.result import FitResult
from sft.observation import Observation, fill_depth_holes, normals_from_depth
from sft.settings import Settings
from sft.template import Template

__all__ = ["DEFAULT_CHECKPOINT", "DEFAULT_FAMILY_CHECKPOINT", "DeformNetSettings", "predict", "network_for", "is_family_checkpoint",
           "estimate_deformnet"]

DEFAULT_CHECKPOINT = Path(__file__).parent / "weights" / "deformnet.pt"
#: The family model (:mod:`sft.learned.general`): any flat grid cloth the 4 x 6 model was not made for.
DEFAULT_FAMILY_CHECKPOINT = Path(__file__).parent / "weights" / "deformnet-family.pt"


# Loaded models, newest last, keyed by checkpoint file (path and mtime) and template signature; and
# the refusals of the same keys (a checkpoint made for another template), so that a template the
# 4 x 6 model refuses does not read its file again on every prediction.
_MODELS: dict[tuple, torch.nn.Module] = {}
_REFUSED: dict[tuple, InputError] = {}
_MAX_MODELS = 4


def _model_for(template: Template, checkpoint: str | os.PathLike | None):
    from sft.learned.checkpoint import load_model, template_signature

    path = Path(checkpoint) if checkpoint is not None else DEFAULT_CHECKPOINT
    if not path.is_file():
        raise InputError(f"no DeformNet weights at {path}; train some with `sft train` and pass checkpoint=PATH")
    key = (str(path), path.stat().st_mtime, tuple(sorted((k, str(v)) for k, v in template_signature(template).items())))
    if key in _REFUSED:
        raise _REFUSED[key]
    if key not in _MODELS:
        try:
            model = load_model(path, template)
        except InputError as exc:
            if len(_REFUSED) >= 16:
                _REFUSED.pop(next(iter(_REFUSED)))
            _REFUSED[key] = exc
            raise
        if len(_MODELS) >= _MAX_MODELS:
            _MODELS.pop(next(iter(_MODELS)))
        _MODELS[key] = model
    return _MODELS[key]


def _family_model_for(template: Template, path: Path):
    from sft.learned.general import load_family_model

    key = ("family", str(path), path.stat().st_mtime)
    if key not in _MODELS:
        if len(_MODELS) >= _MAX_MODELS:
            _MODELS.pop(next(iter(_MODELS)))
        _MODELS[key] = load_family_model(path)
    model = _MODELS[key]
    from sft.learned.general import check_grid_template, family_covers

    check_grid_template(template)
    why = family_covers(model.config.family, template)
    if why:
        raise InputError(f"{path}: made for another family of cloths: {why}")
    return model


def is_family_checkpoint(path: Path) -> bool:
    """Whether ``path`` holds a family DeformNet checkpoint (False for anything unreadable)."""
    path = Path(path)
    return path.is_file() and _is_family_file(str(path), path.stat().st_mtime)


@functools.lru_cache(maxsize=16)
def _is_family_file(path: str, mtime: float) -> bool:
    from sft.learned.general import FAMILY_FORMAT

    try:
        state = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except Exception:  # unreadable: the template loader says why
        return False
    return isinstance(state, dict) and state.get("format") == FAMILY_FORMAT


def network_for(template: Template, checkpoint: str | os.PathLike | None = None) -> tuple[str, Path]:
    """Which network predicts for ``template``: ``('template', path)`` for a model made for this
    template (the shipped 4 x 6 one by default), ``('family', path)`` for the family model.

    Without ``checkpoint``: the shipped template model when it was made for ``template``, else the
    shipped family model for any flat grid.

    Raises:
        InputError: no network fits (a template that is not a flat grid, outside the family, or no
            weights); the message says why for each network tried.
    """
    if checkpoint is not None:
        path = Path(checkpoint)
        if not path.is_file():
            raise InputError(f"no DeformNet weights at {path}; train some with `sft train` and pass checkpoint=PATH")
        if is_family_checkpoint(path):
            _family_model_for(template, path)
            return "family", path
        _model_for(template, path)
        return "template", path
    reasons = []
    if DEFAULT_CHECKPOINT.is_file():
        try:
            _model_for(template, DEFAULT_CHECKPOINT)
            return "template", DEFAULT_CHECKPOINT
        except InputError as exc:
            reasons.append(str(exc))
    if DEFAULT_FAMILY_CHECKPOINT.is_file():
        try:
            _family_model_for(template, DEFAULT_FAMILY_CHECKPOINT)
            return "family", DEFAULT_FAMILY_CHECKPOINT
        except InputError as exc:
            reasons.append(str(exc))
    else:
        reasons.append(f"no family model at {DEFAULT_FAMILY_CHECKPOINT}")
    raise InputError("no DeformNet fits this template: " + "; ".join(reasons))


NORMALS_INPUTS = ("given", "depth")


def predict(obs: Observation, template: Template, *, checkpoint: str | os.PathLike | None = None,
            normals: str = "given") -> torch.Tensor:
    """(V, 3) vertices predicted by DeformNet from one observation.

    Depth holes inside the mask are filled first (:func:`sft.observation.fill_depth_holes`).
    ``normals`` is the network's normals input: ``"given"``, the observation's own (a renderer's
    exact face normals, or those computed from a camera's depth); ``"depth"``, computed from its
    depth (:func:`sft.observation.normals_from_depth`) whatever it holds, as a camera's would be.
    A depth-only observation (``obs.has_rgb`` False) given to a model that takes RGB gets a flat
    grey cloth (0.5 inside the mask, 0 outside) as its colour image; and since no colour tells the
    two half-turns of the placement apart, the prediction is made from both and the one whose
    render agrees best with the observed silhouette and depth is kept
    (:func:`sft.classical.rigid.render_score`). CHANGELOG.md has the measured effect of both.
    """
    _check_normals_input(normals, "normals")
    return _predict_with(obs, template, *network_for(template, checkpoint), normals=normals)


def _check_normals_input(value, name: str) -> None:
    if value not in NORMALS_INPUTS:
        raise InputError(f"{name} must be one of {NORMALS_INPUTS}, got {value!r}")


def _predict_with(obs: Observation, template: Template, kind: str, path: Path, *, normals: str = "given") -> torch.Tensor:
    """:func:`predict` with the network :func:`network_for` chose."""
    if normals == "depth":
        obs = replace(obs, normals=normals_from_depth(obs.depth[None], obs.camera)[0])
    obs = fill_depth_holes(obs)  # the networks were trained on renders without holes
    if kind == "family":
        from sft.learned.general import predict_family

        return predict_family(_family_model_for(template, path), obs, template)
    model = _model_for(template, path)
    rgb = obs.rgb
    if not obs.has_rgb and "rgb" in model.config.modalities:
        rgb = 0.5 * obs.mask.to(torch.float32).expand(3, -1, -1)
    with torch.no_grad():
        disp = model(rgb[None].float(), obs.depth[None].float(), obs.normals[None].float())[0].float()
    if model.config.relative_to == "placement":
        if obs.has_rgb:
            from sft.learned.placement import placement

            placed, rot = placement(obs, template)
            return placed + disp @ rot.T
        from sft.classical.rigid import render_score
        from sft.learned.placement import half_turn_placements

        shapes = [placed + disp @ rot.T for placed, rot in half_turn_placements(obs, template)]
        return min(shapes, key=lambda v: render_score(v, template, obs))
    return template.verts + disp


@dataclass(frozen=True)
class DeformNetSettings(Settings):
    """Attributes: ``checkpoint``, the weights' file (None: the shipped ones); ``normals``, the
    network's normals input (:func:`predict`): ``"given"`` (the observation's) or ``"depth"``
    (computed from its depth)."""

    checkpoint: str | None = None
    normals: str = "given"

    def _check(self) -> None:
        if self.checkpoint is not None and not isinstance(self.checkpoint, (str, os.PathLike)):
            raise InputError(f"network.checkpoint must be a file path or null, got {self.checkpoint!r}")
        _check_normals_input(self.normals, "network.normals")


def estimate_deformnet(obs: Observation, template: Template, settings: DeformNetSettings | None = None) -> FitResult:
    """DeformNet's prediction (the shipped weights unless ``settings.checkpoint`` names others).

    A missing checkpoint, or one made for another template or image size, gives a failed result
    that says why."""
    settings = DeformNetSettings() if settings is None else settings
    try:
        kind, path = network_for(template, settings.checkpoint)
        verts = _predict_with(obs, template, kind, path, normals=settings.normals)
    except ValueError as exc:  # no weights, another template, another image size
        return FitResult(vertices=template.verts.clone(), method="deformnet", success=False, message=str(exc))
    note = "" if obs.has_rgb else " (depth only: a grey cloth as its colour input, the placement's half turn chosen by depth)"
    if kind == "family":
        note = " of the family model (any grid cloth; one of the cloth's symmetric labellings)" + (
            "" if obs.has_rgb else ", depth only")
    return FitResult(vertices=verts, method="deformnet", message="DeformNet prediction" + note, info={"network": kind})
