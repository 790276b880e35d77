from __future__ import annotations

import dataclasses
import math

import numpy as np

import pytest
import torch

import sft
from sft.pointcloud import observed_points


def _moved(template, angle_deg, shift):
    a = math.radians(angle_deg)
    rot = torch.tensor([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
    return template.verts @ rot.T + torch.tensor([shift[0], shift[1], 0.0])


@pytest.fixture
def camera():
    return sft.Camera.look_at(eye=(0.3, -4.0, 6.0), target=(0.2, 0.1, 0.0), width=96, height=96, fov_deg=45.0)


@pytest.mark.parametrize("angle", [25.0, 160.0, -70.0])
def test_template_placement_recovers_a_rigid_pose(camera, angle, observe):
    template = sft.Template.grid(2.0, 3.0, 9, 13, texture_px_per_unit=64)
    truth = _moved(template, angle, (0.3, -0.2))
    result = sft.fit(observe(template, truth, camera), template, method="template")
    err = (result.vertices - truth).norm(dim=-1).mean()
    assert float(err) < 0.08  # a pixel covers about 0.065 units at this distance


def test_rigid_icp_recovers_a_lifted_tilted_sheet(camera, observe):
    template = sft.Template.grid(2.0, 3.0, 9, 13, texture_px_per_unit=64)
    a = math.radians(12.0)  # tilted about x and lifted: the flat placement alone cannot match it
    tilt = torch.tensor([[1.0, 0.0, 0.0], [0.0, math.cos(a), -math.sin(a)], [0.0, math.sin(a), math.cos(a)]])
    truth = _moved(template, 40.0, (0.1, 0.2)) @ tilt.T + torch.tensor([0.0, 0.0, 0.4])
    obs = observe(template, truth, camera)
    flat = sft.fit(obs, template, method="template")
    icp = sft.fit(obs, template, method="rigid-icp")
    err_flat = float((flat.vertices - truth).norm(dim=-1).mean())
    err_icp = float((icp.vertices - truth).norm(dim=-1).mean())
    assert icp.success and err_icp < 0.1 and err_icp < 0.5 * err_flat


def test_rigid_icp_needs_depth(camera, observe):
    template = sft.Template.grid(2.0, 3.0, 5, 7, texture_px_per_unit=16)
    obs = observe(template, template.verts, camera)
    no_depth = sft.Observation(rgb=obs.rgb, depth=torch.zeros_like(obs.depth), normals=obs.normals, mask=obs.mask, camera=camera)
    result = sft.fit(no_depth, template, method="rigid-icp")
    assert not result and "too few observed points" in result.message
    # the flat placement still works from the mask alone (rays cut with the table)
    placed = sft.fit(no_depth, template, method="template")
    assert float((placed.vertices - template.verts).norm(dim=-1).mean()) < 0.1


def test_empty_mask(camera, observe):
    template = sft.Template.grid(2.0, 3.0, 5, 7, texture_px_per_unit=16)
    obs = observe(template, template.verts, camera)
    empty = sft.Observation(rgb=obs.rgb, depth=torch.zeros_like(obs.depth), normals=obs.normals,
                            mask=torch.zeros_like(obs.mask), camera=camera)
    with pytest.raises(ValueError, match="mask is empty"):
        sft.fit(empty, template, method="template")


def test_observed_points(camera, observe):
    template = sft.Template.grid(2.0, 3.0, 5, 7, texture_px_per_unit=16)
    truth = template.verts + torch.tensor([0.0, 0.0, 0.25])
    pts = observed_points(observe(template, truth, camera))
    assert len(pts) > 500
    assert torch.allclose(pts.points[:, 2], torch.tensor(0.25), atol=1e-4)  # on the lifted plane
    assert (pts.normals[:, 2].abs() > 0.999).all()
    to_camera = camera.center[0] - pts.points
    assert ((pts.normals * to_camera).sum(-1) > 0).all()  # facing the camera


def test_observed_points_canonical_order(camera, observe, monkeypatch):
    # Open3D's parallel back-projection hands the points back in a varying order; observed_points
    # sorts them, so a shuffled Open3D result gives the same cloud in the same order.
    import sft.pointcloud as pc

    template = sft.Template.grid(2.0, 3.0, 5, 7, texture_px_per_unit=16)
    obs = observe(template, template.verts + torch.tensor([0.0, 0.0, 0.25]), camera)
    first = observed_points(obs)
    p = first.points.numpy()
    assert (np.lexsort(p.T[::-1]) == np.arange(len(p))).all()
    real = pc.o3d.t.geometry.PointCloud.create_from_depth_image

    def shuffled(*args, **kwargs):
        pcd = real(*args, **kwargs)
        pos = pcd.point.positions.numpy()[::-1].copy()
        return pc.o3d.t.geometry.PointCloud(pc.o3d.core.Tensor(pos))

    monkeypatch.setattr(pc.o3d.t.geometry.PointCloud, "create_from_depth_image", shuffled)
    again = observed_points(dataclasses.replace(obs))  # another observation object: computed again
    assert torch.equal(again.points, first.points) and torch.equal(again.normals, first.normals)


def test_observed_points_once_per_observation(camera, observe, monkeypatch):
    # The placement and the refinement of one fit both ask for the points: they are computed once
    # per observation object and options, and each caller gets tensors of its own.
    import sft.pointcloud as pc

    template = sft.Template.grid(2.0, 3.0, 5, 7, texture_px_per_unit=16)
    obs = observe(template, template.verts + torch.tensor([0.0, 0.0, 0.25]), camera)
    calls = []
    real = pc._observed_points
    monkeypatch.setattr(pc, "_observed_points", lambda *a, **k: calls.append(k) or real(*a, **k))
    first = observed_points(obs, normals=False)
    first.points.add_(100.0)  # a caller's change does not reach the next caller
    second = observed_points(obs, normals=False)
    assert len(calls) == 1
    assert torch.equal(second.points, real(obs, **calls[0]).points)
    observed_points(obs)  # other options: computed
    other = observed_points(dataclasses.replace(obs), normals=False)  # another observation: computed
    assert len(calls) == 3
    assert torch.equal(other.points, second.points)
