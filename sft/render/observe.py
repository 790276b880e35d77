"""Render a mesh file into an observation folder (what `sft render` does)."""

from __future__ import annotations

import json
import os
from pathlib import Path

from sft.camera import Camera
from sft.errors import InputError
from sft.observation import DEFAULT_DEPTH_SCALE, Observation
from sft.render.raycast import render_template
from sft.template import Template

__all__ = ["render_observation", "OBSERVATION_FILES"]

OBSERVATION_FILES = ("rgb.png", "depth.png", "depth.npy", "normals.png", "mask.png", "camera.json")


def render_observation(
    mesh: str | os.PathLike | Template,
    camera: str | os.PathLike | Camera,
    out: str | os.PathLike,
    *,
    depth_format: str = "png",
    depth_scale: float | None = None,
    overwrite: bool = False,
) -> Observation:
    """Render ``mesh`` (a file with UVs, or a Template) seen by ``camera`` and save it to ``out``.

    Refuses to replace an existing observation in ``out`` unless ``overwrite``.
    """
    out = Path(out)
    if not overwrite and any((out / name).exists() for name in OBSERVATION_FILES):
        raise InputError(f"{out}: already holds an observation; pass overwrite=True (--overwrite) to replace it")
    template = mesh if isinstance(mesh, Template) else Template.load(mesh)
    if isinstance(camera, Camera):
        cam = camera
        scale = depth_scale
    else:
        cam = Camera.load(camera)
        scale = depth_scale if depth_scale is not None else json.loads(Path(camera).read_text()).get("depth_scale")
    if len(cam) != 1:
        raise ValueError(f"render_observation takes one camera, got {len(cam)}")
    images = render_template(template, cam)
    if not images.mask.any():
        raise InputError("the mesh is not in the camera's view: the rendered mask is empty")
    obs = Observation(
        rgb=images.rgb[0], depth=images.depth[0], normals=images.normals[0], mask=images.mask[0], camera=cam,
        depth_scale=float(scale) if scale is not None else DEFAULT_DEPTH_SCALE,
    )
    obs.save(out, depth_format=depth_format)
    return obs
