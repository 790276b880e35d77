from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import sft
from sft.classical.matching import texture_matches, uv_to_surface


@pytest.fixture(scope="module")
def textured():
    return sft.Template.grid(2.0, 3.0, 9, 13, texture_px_per_unit=128)


@pytest.fixture(scope="module")
def camera():
    return sft.Camera.look_at(eye=(0.0, 0.0, 5.0), target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), width=160, height=160, fov_deg=45.0)


def _inside(p, tri):
    """Slow reference: barycentrics of p in tri (3, 2), or None when outside."""
    m = np.stack([tri[1] - tri[0], tri[2] - tri[0]], 1)
    l1, l2 = np.linalg.solve(m, p - tri[0])
    b = np.array([1 - l1 - l2, l1, l2])
    return b if (b >= -1e-9).all() else None


def test_uv_to_surface_against_brute_force(textured):
    rng = np.random.default_rng(0)
    uv = rng.uniform(0.01, 0.99, size=(200, 2))
    face, bary = uv_to_surface(textured, uv)
    tri_uv = textured.uvs.double().numpy()[textured.faces.numpy()]
    assert (face >= 0).all()
    np.testing.assert_allclose(np.einsum("nk,nkd->nd", bary, tri_uv[face]), uv, atol=1e-9)
    for p, f in zip(uv[:40], face[:40]):
        assert f in [k for k in range(len(tri_uv)) if _inside(p, tri_uv[k]) is not None]


def test_uv_outside_every_face(textured):
    half = sft.Template(textured.verts, textured.faces[: len(textured.faces) // 2], textured.uvs, textured.texture)
    centroids = textured.uvs.double().numpy()[textured.faces.numpy()].mean(1)
    kept, removed = centroids[: len(half.faces)], centroids[len(half.faces):]
    face, _ = uv_to_surface(half, np.concatenate([kept[:5], removed[-5:]]))
    np.testing.assert_array_equal(face, [0, 1, 2, 3, 4, -1, -1, -1, -1, -1])


def _reprojection(matches, template, verts, camera):
    p = matches.surface_points(verts, template.faces)
    px = camera.to(dtype=torch.float64).project(torch.from_numpy(p)[None])[0].numpy()
    return np.linalg.norm(px - matches.pixels, axis=1)


def test_matches_on_a_textured_render(textured, camera, observe):
    truth = textured.verts.clone()
    truth[:, 2] = 0.2 * torch.sin(1.5 * truth[:, 0]) + 0.2
    obs = observe(textured, truth, camera)
    m = texture_matches(obs, textured)
    assert len(m) >= 15, m.counts
    err = _reprojection(m, textured, truth, camera)
    assert np.mean(err < 1.5) > 0.9
    assert m.has_depth.all()
    assert m.mirrored[err < 1.5].mean() < 0.1  # the front shows the texture as it is


def test_matches_on_the_mirrored_back(textured, camera, observe):
    a = math.pi  # turned face down about the y axis: the camera sees the back, mirrored
    rot = torch.tensor([[math.cos(a), 0.0, math.sin(a)], [0.0, 1.0, 0.0], [-math.sin(a), 0.0, math.cos(a)]])
    truth = textured.verts @ rot.T + torch.tensor([0.0, 0.0, 0.1])
    obs = observe(textured, truth, camera)
    m = texture_matches(obs, textured)
    good = _reprojection(m, textured, truth, camera) < 1.5
    assert good.sum() >= 15 and m.mirrored[good].mean() > 0.9, m.counts
    assert good.sum() > len(texture_matches(obs, textured, mirrored=False))


def test_plain_texture_has_no_matches(camera, observe):
    plain = sft.Template.grid(2.0, 3.0, 9, 13, texture="plain", texture_px_per_unit=64)
    m = texture_matches(observe(plain, plain.verts, camera), plain)
    assert len(m) == 0 and m.counts["texture_keypoints"] == 0


def test_bad_input(textured):
    with pytest.raises(TypeError, match="sft.Observation"):
        texture_matches("obs", textured)
