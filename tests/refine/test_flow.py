from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from sft.refine import DEFAULT_WEIGHTS, WIDE_WEIGHTS, RefineSettings, refine, refinement_losses
from sft.refine.flow import flow_matches
from sft.render.splat import splat


def _slid(truth, dy):
    start = truth.clone()
    start[:, 1] += dy
    start[:, 2] = 0.25 * torch.cos(1.2 * start[:, 1]) + 0.25  # the same surface, the cloth slid along it
    return start


def _residuals(matches, verts, t):
    return np.linalg.norm(matches.surface_points(verts, t.faces) - matches.points, axis=1)


def test_flow_matches_at_the_truth(setup):
    t, truth, obs = setup
    m = flow_matches(obs, t, truth, max_matches=200)
    assert len(m) == 200 and m.has_depth.all() and not m.mirrored.any()
    assert np.allclose(m.bary.sum(1), 1.0) and (m.bary >= 0).all()
    assert np.median(_residuals(m, truth, t)) < 0.01  # the surface point seen where it is drawn
    assert len(flow_matches(obs, t, truth, max_matches=50)) == 50


def test_flow_matches_from_the_estimates_hits(setup):
    """Given the estimate's ray hits, the flow shades its image from them (no render): the same
    correspondences, within the flow's own tolerance."""
    from sft.render.raycast import raycast_hits

    t, truth, obs = setup
    start = _slid(truth, 0.12)
    m = flow_matches(obs, t, start, hits=raycast_hits(start, t.faces, obs.camera))
    assert len(m) > 100 and np.allclose(m.bary.sum(1), 1.0)
    assert np.median(_residuals(m, start, t)) > 0.08
    assert np.median(_residuals(m, truth, t)) < 0.03


def test_flow_matches_point_to_where_the_texture_went(setup):
    """Started slid by 0.12 (about 2 pixels), the flow says where each drawn point was seen."""
    t, truth, obs = setup
    start = _slid(truth, 0.12)
    m = flow_matches(obs, t, start)
    assert len(m) > 100
    assert np.median(_residuals(m, start, t)) > 0.08
    assert np.median(_residuals(m, truth, t)) < 0.03


def test_flow_term_undoes_a_slide(setup):
    t, truth, obs = setup
    start = _slid(truth, 0.3)
    before = float((start - truth).norm(dim=-1).mean())
    weights = dataclasses.replace(DEFAULT_WEIGHTS, flow=300.0)
    errors = {}
    for name, every in (("without", 0), ("with", 25)):
        result = refine(obs, t, start, RefineSettings(iterations=100, weights=weights, flow_every=every))
        errors[name] = float((result.vertices - truth).norm(dim=-1).mean())
    assert errors["with"] < 0.2 * before and errors["with"] < 0.6 * errors["without"], errors


def test_flow_input_errors(setup):
    t, truth, obs = setup
    with pytest.raises(ValueError, match="preset"):
        flow_matches(obs, t, truth, preset="slow")
    with pytest.raises(ValueError, match="shape"):
        flow_matches(obs, t, truth[:-1])
    with pytest.raises(ValueError, match="max_matches"):
        flow_matches(obs, t, truth, max_matches=0)
    with pytest.raises(ValueError, match="flow_every"):
        refine(obs, t, truth, RefineSettings(iterations=1, flow_every=-1))
    with pytest.raises(ValueError, match="wide_until"):
        refine(obs, t, truth, RefineSettings(iterations=1, wide_until=0.0))
    with pytest.raises(ValueError, match="flow_sigma"):
        refine(obs, t, truth, RefineSettings(iterations=1, flow_sigma=0.0))


def test_wide_terms_fade_out(setup):
    t, truth, obs = setup
    weights = WIDE_WEIGHTS.to_dict()
    result = refine(obs, t, _slid(truth, 0.1), RefineSettings(iterations=10, weights="wide", flow_every=5, wide_until=0.5, patience=100))
    for it, step in enumerate(result.history):
        fade = max(0.0, 1.0 - it / 5.0)
        expected = sum(w * (fade if k in ("rgb_coarse", "flow") else 1.0) * step[k] for k, w in weights.items())
        assert step["total"] == pytest.approx(expected, rel=1e-5)
    assert result.history[0]["flow"] > 0 and result.history[0]["rgb_coarse"] > 0
    plain = refine(obs, t, truth, RefineSettings(iterations=2, weights="default", flow_every=5))
    assert plain.history[0]["flow"] == 0.0  # no flow weight, no flow correspondences


def _window_means_loop(img, weight, sigma):
    """Slow reference: 2 x 2 block means (the odd last row / column dropped), then at each block the
    normalised Gaussian average (window sigma / 2, zero outside the image)."""
    h, w = weight.shape[0] // 2, weight.shape[1] // 2
    blocks = lambda x: x[..., : 2 * h, : 2 * w].reshape(*x.shape[:-2], h, 2, w, 2).mean(axis=(-3, -1))  # noqa: E731
    wimg, wp = blocks(img * weight), blocks(weight)
    s = sigma / 2.0
    k = int(3 * s)
    g = np.exp(-0.5 * (np.arange(-k, k + 1) / s) ** 2)
    g /= g.sum()
    out = np.zeros((img.shape[0], h, w))
    for y in range(h):
        for x in range(w):
            num, den = np.zeros(img.shape[0]), 0.0
            for dy in range(-k, k + 1):
                for dx in range(-k, k + 1):
                    yy, xx = y + dy, x + dx
                    if 0 <= yy < h and 0 <= xx < w:
                        num += g[dy + k] * g[dx + k] * wimg[:, yy, xx]
                        den += g[dy + k] * g[dx + k] * wp[yy, xx]
            out[:, y, x] = num / max(den, 1e-3)
    return out, wp


def test_coarse_rgb_against_a_loop():
    from sft.refine.losses import _coarse_rgb

    gen = torch.Generator().manual_seed(0)
    for shape in ((9, 11), (10, 12)):
        a = torch.rand(1, 3, *shape, generator=gen, dtype=torch.float64)
        b = torch.rand(1, 3, *shape, generator=gen, dtype=torch.float64)
        weight = (torch.rand(1, 1, *shape, generator=gen) > 0.3).double()
        sigma = 3.0
        got = float(_coarse_rgb(a, b, weight, sigma))
        wa, wp = _window_means_loop(a[0].numpy(), weight[0, 0].numpy(), sigma)
        wb, _ = _window_means_loop(b[0].numpy(), weight[0, 0].numpy(), sigma)
        expected = 4.0 * float((((wa - wb) ** 2).sum(0) * wp).sum())
        assert got == pytest.approx(expected, rel=1e-6), shape
        assert float(_coarse_rgb(a, a, weight, sigma)) == pytest.approx(0.0, abs=1e-12)


def test_coarse_rgb_reaches_further_than_the_fine_term(setup):
    """Slid along the cloth by 0.35 and by 0.7 (about 5 and 9 pixels): the fine texture's term has
    all but flattened out (no slope left to follow), the window-averaged colours still grow."""
    t, truth, obs = setup
    images = {"rgb": obs.rgb[None], "depth": obs.depth[None], "normals": obs.normals[None], "mask": obs.mask[None]}

    def terms(verts):
        rendered = splat(verts[None], t.faces, obs.camera, uvs=t.uvs, texture=t.texture_tensor())
        return refinement_losses(verts[None], rendered, images, None, None, faces=t.faces, edges=t.edges,
                                 rest_lengths=t.rest_edge_lengths, scale=t.shorter_side, coarse_sigma=3.0)

    at, near, far = terms(truth), terms(_slid(truth, 0.35)), terms(_slid(truth, 0.7))
    assert float(far["rgb"]) < 1.2 * float(near["rgb"])
    assert float(far["rgb_coarse"]) > 2.0 * float(near["rgb_coarse"]) > 2.0 * 10 * float(at["rgb_coarse"])
