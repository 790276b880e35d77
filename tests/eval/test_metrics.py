from __future__ import annotations

import math

import pytest
import torch

import sft
from sft.eval.metrics import evaluate, hausdorff_distance, surface_chamfer
from sft.geometry.surface import sample_surface, visible_vertices
from sft.render import raycast, render_template


@pytest.fixture
def scene(small_template, top_camera):
    truth = small_template.verts.clone()
    truth[:, 2] = 0.1 * torch.sin(truth[:, 0])
    r = render_template(small_template, top_camera, truth)
    obs = sft.Observation(rgb=r.rgb[0], depth=r.depth[0], normals=r.normals[0], mask=r.mask[0], camera=top_camera)
    return small_template, truth, obs, r.face_ids


def test_translation_error_equals_translation(scene):
    template, truth, obs, face_ids = scene
    shift = torch.tensor([0.03, -0.04, 0.0])  # |shift| = 0.05
    m = evaluate(truth + shift, truth, template, obs=obs, face_ids=face_ids)
    assert m["mean_vertex_error"] == pytest.approx(0.05, abs=1e-6)
    assert m["max_vertex_error"] == pytest.approx(0.05, abs=1e-6)
    assert m["mean_vertex_error_fraction"] == pytest.approx(0.05 / template.shorter_side, rel=1e-5)
    assert m["hausdorff"] == pytest.approx(0.05, rel=0.05)
    assert m["normal_angle_deg"] == pytest.approx(0.0, abs=1e-4)
    exact = evaluate(truth, truth, template, obs=obs, face_ids=face_ids)
    assert m["edge_stretch_max"] == pytest.approx(exact["edge_stretch_max"], abs=1e-6)  # rigid motion: no change
    assert exact["edge_stretch_max"] > 0  # the bend itself stretches the rest edges
    assert exact["mean_vertex_error"] == 0.0 and exact["chamfer"] < 0.02
    assert exact["mask_iou"] == pytest.approx(1.0) and exact["depth_mae"] == pytest.approx(0.0, abs=1e-6)
    assert exact["rgb_ssim"] == pytest.approx(1.0, abs=1e-6)


def test_occluded_half_only_in_occluded_error(small_template, top_camera):
    # Lift the upper rows (y > 0) high above the lower rows' far side? Simpler: hide the left half
    # under an opaque card in the render, then reflect that hidden half: only occluded error grows.
    t = small_template
    truth = t.verts.clone()
    left = truth[:, 0] < -1e-6
    card = torch.tensor([[-2.0, -2.0, 1.0], [0.0, -2.0, 1.0], [0.0, 2.0, 1.0], [-2.0, 2.0, 1.0]])
    verts = torch.cat([truth, card])
    faces = torch.cat([t.faces, torch.tensor([[0, 1, 2], [0, 2, 3]]) + t.num_verts])
    ids = raycast(verts, faces, top_camera).face_ids
    ids = torch.where(ids >= t.num_faces, torch.full_like(ids, -1), ids)  # the card is not the cloth
    vis = visible_vertices(ids, t.faces, t.num_verts)
    assert not vis[left & (truth[:, 0] < -0.6)].any() and vis[truth[:, 0] > 0.1].all()
    estimate = truth.clone()
    estimate[left, 2] = -estimate[left, 2] + 0.3  # reflected and lifted: wrong only where hidden
    m = evaluate(estimate, truth, t, face_ids=ids)
    assert m["visible_vertex_error"] < 1e-6
    assert m["occluded_vertex_error"] == pytest.approx(0.3, abs=1e-5)
    assert 0.3 < m["occluded_fraction"] < 0.6


def test_surface_sampling_and_chamfer(small_template):
    pts = sample_surface(small_template.verts, small_template.faces, 4000)
    assert pts.shape == (4000, 3)
    # uniform on the 2 x 3 rectangle: mean at the centre, spread of a uniform distribution
    assert torch.allclose(pts.mean(0), torch.zeros(3), atol=0.05)
    assert float(pts[:, 0].var()) == pytest.approx(4.0 / 12.0, rel=0.08)
    lifted = small_template.verts + torch.tensor([0.0, 0.0, 0.2])
    assert surface_chamfer(lifted, small_template.verts, small_template.faces) == pytest.approx(0.2, abs=0.01)
    assert hausdorff_distance(lifted, small_template.verts, small_template.faces) == pytest.approx(0.2, rel=1e-3)


def test_exception(small_template):
    with pytest.raises(ValueError, match=r"estimate must have shape \(35, 3\)"):
        evaluate(torch.zeros(3, 3), small_template.verts, small_template)


def test_nan_when_nothing_occluded(scene):
    template, truth, obs, face_ids = scene
    m = evaluate(truth, truth, template, face_ids=face_ids)
    if m["occluded_fraction"] == 0:
        assert math.isnan(m["occluded_vertex_error"])
