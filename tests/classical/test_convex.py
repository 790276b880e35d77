from __future__ import annotations

import numpy as np
import pytest
import torch

import sft
from sft.classical.convex import solve_convex_sft
from sft.geometry.correspondences import Matches


@pytest.fixture(scope="module")
def template():
    return sft.Template.grid(2.0, 3.0, 9, 13, texture_px_per_unit=128)


@pytest.fixture(scope="module")
def camera():
    return sft.Camera.look_at(eye=(0.0, 0.0, 5.0), target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), width=160, height=160, fov_deg=45.0)


def _exact_matches(template, truth, camera, n=40, seed=0):
    rng = np.random.default_rng(seed)
    faces = rng.integers(0, template.num_faces, n)
    bary = rng.dirichlet(np.ones(3), n)
    p = np.einsum("nk,nkd->nd", bary, truth.double().numpy()[template.faces.numpy()[faces]])
    px = camera.to(dtype=torch.float64).project(torch.from_numpy(p)[None])[0].numpy()
    return Matches(px, faces, bary, p, np.zeros(n, bool))


def _edge_ratio(template, x):
    e = template.edges.numpy()
    return np.linalg.norm(x[e[:, 0]] - x[e[:, 1]], axis=1) / template.rest_edge_lengths.double().numpy()


def test_socp_recovers_a_flat_sheet_seen_straight_on(template, camera, observe):
    truth = template.verts.clone()
    obs = observe(template, truth, camera)
    matches = _exact_matches(template, truth, camera)
    for use_depth in (True, False):
        x, info = solve_convex_sft(obs, template, matches, use_depth=use_depth, reference=truth.double().numpy())
        assert info["status"] == "optimal"
        assert np.linalg.norm(x - truth.double().numpy(), axis=1).max() < 1e-3
        assert _edge_ratio(template, x).max() <= 1 + 1e-6  # inextensible


def test_monocular_scale_comes_from_inextensibility(template, camera, observe):
    # Lifted off the table: reprojection alone cannot tell its depth; the edge lengths can.
    truth = template.verts + torch.tensor([0.1, -0.2, 0.6])
    obs = observe(template, truth, camera, depth=False)
    matches = _exact_matches(template, truth, camera)
    matches = Matches(matches.pixels, matches.faces, matches.bary, np.full_like(matches.points, np.nan), matches.mirrored)
    x, info = solve_convex_sft(obs, template, matches, use_depth=False, reference=template.verts.double().numpy(), table=False)
    assert np.linalg.norm(x - truth.double().numpy(), axis=1).mean() < 0.02


def test_convex_sft_on_a_bent_sheet(template, camera, observe):
    truth = template.verts.clone()
    truth[:, 2] = 0.2 * torch.sin(1.5 * truth[:, 0]) + 0.2
    obs = observe(template, truth, camera)
    result = sft.fit(obs, template, method="convex-sft")
    assert result, result.message
    err = float((result.vertices - truth).norm(dim=-1).mean())
    flat = float((sft.fit(obs, template, method="rigid-icp").vertices - truth).norm(dim=-1).mean())
    assert err < 0.06 and err < flat
    assert _edge_ratio(template, result.vertices.double().numpy()).max() <= 1 + 1e-4
    assert result.info["mode"] == "rgbd" and result.info["matches"] >= 15


def test_monocular_mode_without_depth(template, camera, observe):
    obs = observe(template, template.verts, camera, depth=False)
    result = sft.fit(obs, template, method="convex-sft")
    assert result and result.info["mode"] == "monocular" and "monocular" in result.message
    # Monocular depth is only held by inextensibility and tautness: looser than with depth. The
    # colour descriptors find 3x the matches here (206 against 69), whose summed reprojection
    # residuals outweigh the tautness more: 0.128 on this flat sheet, 0.068 with grey matches;
    # on 10 `paper` samples without depth 0.55 against 0.66 (stop 15).
    assert float((result.vertices - template.verts).norm(dim=-1).mean()) < 0.15
    refused = sft.fit(obs, template, method="convex-sft", settings={"mode": "rgbd"})
    assert not refused and "depth" in refused.message


def test_fails_on_a_plain_texture(camera, observe):
    plain = sft.Template.grid(2.0, 3.0, 9, 13, texture="plain", texture_px_per_unit=64)
    result = sft.fit(observe(plain, plain.verts, camera), plain, method="convex-sft")
    assert not result and "too few texture matches" in result.message
    assert torch.equal(result.vertices, plain.verts)


def test_bad_mode(template, camera, observe):
    with pytest.raises(ValueError, match="mode must be one of"):
        sft.fit(observe(template, template.verts, camera), template, method="convex-sft", settings={"mode": "stereo"})


def test_solver_failure_is_reported(template, camera, monkeypatch, observe):
    import sft.classical.convex as convex

    monkeypatch.setattr(convex, "solve_convex_sft", lambda *a, **k: (None, {"status": "infeasible"}))
    result = sft.fit(observe(template, template.verts, camera), template, method="convex-sft")
    assert not result and "infeasible" in result.message
