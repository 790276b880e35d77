from __future__ import annotations

import math

import numpy as np
import torch

import sft
from sft.classical.arap import _rotations, arap_icp
from sft.pointcloud import observed_points


def _rigid(verts, angle_deg, shift):
    a = math.radians(angle_deg)
    rot = torch.tensor([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
    return verts @ rot.T + torch.tensor(shift)


def test_rotations_recover_a_known_rotation():
    t = sft.Template.grid(2.0, 3.0, 5, 7)
    rest = t.verts.double().numpy()
    a = 0.7
    rot = np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
    rot = rot @ np.array([[math.cos(1.1), -math.sin(1.1), 0], [math.sin(1.1), math.cos(1.1), 0], [0, 0, 1]])
    r = _rotations(rest, rest @ rot.T + 0.3, t.edges.numpy())
    np.testing.assert_allclose(r, np.broadcast_to(rot, r.shape), atol=1e-9)


def test_recovers_a_rigid_motion(observe):
    template = sft.Template.grid(2.0, 3.0, 11, 16, texture_px_per_unit=32)
    camera = sft.Camera.look_at(eye=(0.3, -3.0, 5.0), target=(0.0, 0.0, 0.0), width=128, height=128, fov_deg=45.0)
    truth = _rigid(template.verts, 20.0, [0.2, -0.1, 0.0])
    obs = observe(template, truth, camera)
    start = _rigid(template.verts, 14.0, [0.05, 0.05, 0.0])
    observed = observed_points(obs)
    x, history = arap_icp(obs, template, start, observed.points.double().numpy(),
                          normals=observed.normals.double().numpy(), iterations=40)
    err0 = float((start - truth).norm(dim=-1).mean())
    err = float(np.linalg.norm(x - truth.double().numpy(), axis=1).mean())
    # within a pixel's footprint (about 0.04 units here): the observed points are pixel samples
    assert err < 0.04 < 0.1 < err0 and len(history) >= 2
    # and the result is still the template's shape: edge lengths kept
    e = template.edges.numpy()
    ratio = np.linalg.norm(x[e[:, 0]] - x[e[:, 1]], axis=1) / template.rest_edge_lengths.double().numpy()
    assert abs(ratio - 1).mean() < 0.03


def test_arap_icp_method_falls_back_without_matches(observe):
    plain = sft.Template.grid(2.0, 3.0, 9, 13, texture="plain", texture_px_per_unit=32)
    camera = sft.Camera.look_at(eye=(0.3, -3.0, 5.0), target=(0.0, 0.0, 0.0), width=96, height=96, fov_deg=45.0)
    truth = _rigid(plain.verts, 30.0, [0.1, 0.0, 0.0])
    result = sft.fit(observe(plain, truth, camera), plain, method="arap-icp")
    assert result and result.info["start"] == "rigid-icp" and "convex-sft failed" in result.message
    assert float((result.vertices - truth).norm(dim=-1).mean()) < 0.08


def test_arap_icp_needs_depth(observe):
    t = sft.Template.grid(2.0, 3.0, 5, 7, texture_px_per_unit=16)
    camera = sft.Camera.look_at(eye=(0.0, -3.0, 5.0), target=(0.0, 0.0, 0.0), width=64, height=64)
    result = sft.fit(observe(t, t.verts, camera, depth=False), t, method="arap-icp")
    assert not result and "needs depth" in result.message
