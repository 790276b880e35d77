"""The refinement tests' scene: a 2 x 3 textured sheet bent smoothly above the table, rendered exactly."""

from __future__ import annotations

import pytest
import torch

import sft
from sft.render import render_template


@pytest.fixture
def setup():
    """(template, true vertices, exact observation) of the bent sheet seen obliquely at 64 x 64."""
    t = sft.Template.grid(2.0, 3.0, 9, 13, texture_px_per_unit=48)
    truth = t.verts.clone()
    truth[:, 2] = 0.25 * torch.cos(1.2 * truth[:, 1]) + 0.25  # a smooth bend, above the table
    camera = sft.Camera.look_at(eye=(0.3, -3.5, 5.0), target=(0.0, 0.0, 0.2), width=64, height=64, fov_deg=45.0)
    r = render_template(t, camera, truth)
    obs = sft.Observation(rgb=r.rgb[0], depth=r.depth[0], normals=r.normals[0], mask=r.mask[0], camera=camera)
    return t, truth, obs
