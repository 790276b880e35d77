"""Regenerate the bundled examples: ``python -m sft.examples._make``.

``towel``: test sample 28 of the ``paper`` protocol (the 4 x 6 textured cloth after one grasp, an
exact 128 x 128 render), a sample whose ``hybrid`` error lies near that protocol's median.

``towel-plain``: test sample 0 of the ``plain`` protocol (the same setting with a plain cloth).

``towel-fold``: the default 4 x 6 textured template, its far end rolled isometrically over a cylinder
(so part of the cloth hides under the curl), turned and shifted on the table, seen obliquely by a
128 x 128 camera. The true mesh is saved as ``gt_mesh.obj`` beside the observation.

``towel-sensor``: the ``towel-fold`` cloth as a 0.4 x 0.6 m cloth (0.1 m per template unit) through the
simulated depth sensor (:mod:`sft.rgbd.sensor`: depth noise growing with distance, millimetre
quantization, holes at grazing angles, flying pixels at edges, a wooden table and a red box in
view) at 320 x 240: ``rgb.png``, a 16-bit ``depth.png`` in millimetres and Open3D's
``intrinsics.json``, no pose, no mask; ``truth.json`` holds the true camera pose and vertices
(metres) for tests.
"""

from __future__ import annotations

import math
from pathlib import Path

import torch

from sft.camera import Camera
from sft.render.observe import render_observation
from sft.template import Template

__all__ = ["make_protocol_sample", "make_towel_fold", "make_towel_sensor", "rolled_towel"]

TYPICAL_PAPER_SAMPLE = 28


def rolled_towel(template: Template, *, start: float = 0.5, radius: float = 1.0, angle_deg: float = 20.0,
                 shift: tuple[float, float] = (0.3, -0.2)) -> torch.Tensor:
    """(V, 3) vertices: rows with y > ``start`` wrapped onto a cylinder of ``radius`` (an isometry)."""
    v = template.verts.double()
    x, y = v[:, 0], v[:, 1]
    theta = ((y - start) / radius).clamp(min=0.0)
    bent = y > start
    y_new = torch.where(bent, start + radius * torch.sin(theta), y)
    z_new = torch.where(bent, radius * (1.0 - torch.cos(theta)), torch.zeros_like(y))
    a = math.radians(angle_deg)
    xr = math.cos(a) * x - math.sin(a) * y_new + shift[0]
    yr = math.sin(a) * x + math.cos(a) * y_new + shift[1]
    return torch.stack([xr, yr, z_new], dim=-1).float()


def make_protocol_sample(out: Path, protocol: str, index: int) -> None:
    """Export test sample ``index`` of a benchmark protocol (made here, deterministically) to ``out``."""
    import tempfile

    from sft.data import export_sample
    from sft.eval.protocols import get_protocol, protocol_data

    with tempfile.TemporaryDirectory() as root:
        folder = protocol_data(get_protocol(protocol), root, limit=index + 1, progress=False)
        export_sample(folder, index, out, overwrite=True)


def make_towel_fold(out: Path) -> None:
    template = Template.grid()
    verts = rolled_towel(template)
    camera = Camera.look_at(eye=(0.8, -6.5, 8.0), target=(0.0, 0.3, 0.5), width=128, height=128, fov_deg=48.0)
    render_observation(template.with_verts(verts), camera, out, overwrite=True)
    template.save(out / "gt_mesh.obj", verts=verts)


def make_towel_sensor(out: Path) -> None:
    from sft.rgbd.sensor import render_sensor_view, save_sensor_view

    template = Template.grid()
    verts = rolled_towel(template)
    camera = Camera.look_at(eye=(0.8, -6.5, 8.0), target=(0.0, 0.3, 0.5), width=320, height=240, fov_deg=60.0)
    view = render_sensor_view(template, verts, camera, metres_per_unit=0.1, seed=0)
    save_sensor_view(view, out, overwrite=True)


if __name__ == "__main__":
    here = Path(__file__).resolve().parent
    make_protocol_sample(here / "towel", "paper", TYPICAL_PAPER_SAMPLE)
    make_protocol_sample(here / "towel-plain", "plain", 0)
    make_towel_fold(here / "towel-fold")
    make_towel_sensor(here / "towel-sensor")
