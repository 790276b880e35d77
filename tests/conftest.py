"""Shared fixtures. Tests pin torch to one thread: on small shared machines two threads were seen
to run 3-10x slower than one."""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MPLBACKEND", "Agg")
# Caches (texture features) in a folder of the test run's own, not the user's ~/.cache/sft,
# removed when the run ends (a folder given in SFT_CACHE is the caller's and stays).
if "SFT_CACHE" not in os.environ:
    import atexit
    import shutil
    import tempfile

    os.environ["SFT_CACHE"] = tempfile.mkdtemp(prefix="sft-test-cache-")
    atexit.register(shutil.rmtree, os.environ["SFT_CACHE"], ignore_errors=True)

import pytest
import torch

torch.set_num_threads(1)

import sft


@pytest.fixture
def small_template() -> sft.Template:
    """A 2 x 3 cloth with 5 x 7 vertices and a small texture: fast to render and to save."""
    return sft.Template.grid(2.0, 3.0, 5, 7, texture_px_per_unit=16)


@pytest.fixture
def top_camera() -> sft.Camera:
    """A 64 x 64 camera 6 units above the origin looking straight down, image up = world +y."""
    return sft.Camera.look_at(eye=(0.0, 0.0, 6.0), target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), width=64, height=64, fov_deg=40.0)


@pytest.fixture
def oblique_camera() -> sft.Camera:
    return sft.Camera.look_at(eye=(0.5, -5.0, 6.0), target=(0.0, 0.0, 0.0), width=80, height=60, fov_deg=50.0)


def render_observation(template: sft.Template, verts: torch.Tensor, camera: sft.Camera, *, depth: bool = True) -> sft.Observation:
    """The exact render of ``verts`` as an observation; ``depth=False`` blanks the depth (RGB only)."""
    from sft.render import render_template

    r = render_template(template, camera, verts)
    d = r.depth[0] if depth else torch.zeros_like(r.depth[0])
    return sft.Observation(rgb=r.rgb[0], depth=d, normals=r.normals[0], mask=r.mask[0], camera=camera)


@pytest.fixture
def observe():
    """:func:`render_observation`, for tests that render their own scenes."""
    return render_observation


@pytest.fixture(scope="session")
def tiny_split(tmp_path_factory):
    """Six simulated training pairs of a 1 x 1.4 cloth (6 x 8 vertices) at 32 x 32 pixels."""
    from sft.data import generate_split

    template = sft.Template.grid(1.0, 1.4, 6, 8, texture_px_per_unit=32)
    out = tmp_path_factory.mktemp("learned-data")
    generate_split(out, split="train", template=template, workers=1, seed=3, count=6, image_size=(32, 32), progress=False)
    return out / "train"
