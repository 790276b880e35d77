"""Robust penalties of the refinement (sft.refine.losses.robust_penalty, RobustSettings) and depth
holes that neither pull nor push (RefineSettings.neutral_holes)."""

from __future__ import annotations

import math

import pytest
import torch

import sft
from sft.errors import InputError
from sft.refine import RefineSettings, refine
from sft.refine.losses import TERMS, RobustSettings, TermInputs, robust_penalty


@pytest.mark.parametrize("kind", ["none", "huber", "geman-mcclure"])
def test_robust_penalty_against_its_formula(kind):
    c = 0.3
    r = torch.tensor([0.0, 0.1, 0.29, 0.31, 1.0, 5.0], dtype=torch.float64)
    got = robust_penalty(r**2, c, kind)
    for ri, gi in zip(r.tolist(), got.tolist()):
        if kind == "none":
            want = ri**2
        elif kind == "huber":  # twice Huber's function of |r|
            want = ri**2 if abs(ri) <= c else 2 * c * abs(ri) - c**2
        else:
            want = ri**2 * c**2 / (ri**2 + c**2)
        assert gi == pytest.approx(want, rel=1e-12, abs=1e-15)
    if kind != "none":  # bounded slope (Huber) or a bounded cost (Geman-McClure) far out
        assert got[-1] < 5.0**2 / 5


@pytest.mark.parametrize("kind", ["huber", "geman-mcclure"])
def test_gradcheck_robust_penalty(kind):
    # residuals on both sides of the scale, away from the Huber seam (where the second derivative jumps)
    r2 = torch.tensor([0.0, 0.01, 0.05, 0.2, 1.3, 4.0], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: robust_penalty(x, 0.3, kind), (r2,))
    g, = torch.autograd.grad(robust_penalty(r2, 0.3, kind).sum(), r2)
    assert torch.isfinite(g).all() and g[0] == pytest.approx(1.0)  # the squared loss's slope at 0


def test_robust_settings_are_checked():
    with pytest.raises(InputError, match="robust.kind"):
        RobustSettings(kind="cauchy")
    with pytest.raises(InputError, match="robust.depth"):
        RobustSettings(depth=0.0)
    with pytest.raises(InputError, match="robust.anneal"):
        RobustSettings(anneal=0.5)
    s = RefineSettings(robust=RobustSettings(kind="huber", chamfer=0.05), neutral_holes=True)
    assert RefineSettings.from_dict(s.to_dict()) == s


def _inputs(t, obs, verts, robust):
    from sft.pointcloud import observed_points
    from sft.render.splat import splat

    rendered = splat(verts[None], t.faces, obs.camera, uvs=t.uvs, texture=t.texture_tensor())
    images = {"rgb": obs.rgb[None], "depth": obs.depth[None], "normals": obs.normals[None], "mask": obs.mask[None]}
    return TermInputs(verts[None], rendered, images, observed_points(obs).points[None], verts[t.faces].mean(1)[None],
                      t.faces, t.edges, t.rest_edge_lengths, t.shorter_side, robust=robust)


def test_robust_terms_equal_the_squared_ones_for_small_residuals(setup):
    """Residuals all within the scales: each robust term is the squared one; beyond, it is smaller."""
    t, truth, obs = setup
    near = truth + torch.tensor([0.0, 0.0, 0.002])
    big = RobustSettings(kind="huber", depth=10.0, normals=10.0, rgb=10.0, chamfer=10.0)
    fns = {term.name: term.fn for term in TERMS}
    for name in ("rgb", "depth", "normals", "chamfer"):
        plain = fns[name](_inputs(t, obs, near, None))
        assert fns[name](_inputs(t, obs, near, big)) == pytest.approx(float(plain), rel=1e-5)
    far = truth + torch.tensor([0.0, 0.0, 0.6])
    small = RobustSettings(kind="geman-mcclure", depth=0.01, normals=0.05, rgb=0.05, chamfer=0.01)
    for name in ("depth", "chamfer"):
        assert fns[name](_inputs(t, obs, far, small)) < 0.5 * fns[name](_inputs(t, obs, far, None))


def test_chamfer_robust_against_a_loop(setup):
    """The robust Chamfer term: the mean penalty of each direction's nearest squared distance."""
    t, truth, obs = setup
    verts = truth + 0.05 * torch.sin(3.0 * truth[:, [1, 0, 0]])
    x = _inputs(t, obs, verts, RobustSettings(kind="huber", chamfer=0.02))
    got = float(next(term.fn for term in TERMS if term.name == "chamfer")(x))
    o, s = x.observed_points[0].double() / t.shorter_side, x.surface_points[0].double() / t.shorter_side
    d = torch.cdist(o, s) ** 2
    rho = lambda r2: torch.where(r2 <= 0.02**2, r2, 2 * 0.02 * r2.sqrt() - 0.02**2)  # noqa: E731
    want = float(rho(d.min(1).values).mean() + rho(d.min(0).values).mean())
    assert got == pytest.approx(want, rel=1e-4)


def test_a_depth_hole_neither_pulls_nor_pushes(setup):
    """A hole in the observed depth under part of the cloth: with neutral holes the refinement leaves
    that part where the rest of the fit puts it; without, the surface over the hole is drawn to the
    nearest observed points across it (the Chamfer term alone, so that nothing else sees the hole)."""
    from sft.refine import LossWeights

    t, truth, obs = setup
    depth = obs.depth.clone()
    u = obs.camera.project(truth[None])[0]
    hole_verts = (truth[:, 1] > 0.6)
    cols = u[hole_verts, 0]
    rows = u[hole_verts, 1]
    hole = torch.zeros_like(obs.mask)
    hole[0, int(rows.min()) - 1:int(rows.max()) + 2, int(cols.min()) - 1:int(cols.max()) + 2] = True
    hole &= obs.mask
    depth[hole] = 0.0
    holed = sft.Observation(rgb=obs.rgb, depth=depth, normals=obs.normals, mask=obs.mask, camera=obs.camera)
    weights = LossWeights(rgb=0.0, depth=0.0, normals=0.0, silhouette=0.0, chamfer=1.0, smooth=0.0, edge=10.0)
    errs = {}
    for neutral in (False, True):
        s = RefineSettings(weights=weights, iterations=80, neutral_holes=neutral, max_points=5000)
        out = refine(holed, t, truth, s).vertices
        errs[neutral] = float((out - truth)[hole_verts].norm(dim=-1).mean())
    assert errs[True] < 0.5 * errs[False]
    assert errs[True] < 0.02 * t.shorter_side
    assert math.isfinite(errs[False])


def test_edge_weight_against_a_loop():
    """1/4 on the mask's edge, rising with the Euclidean distance to the nearest pixel off the mask
    to 1 at ``band`` pixels in."""
    from sft.refine.refine import _edge_weight

    mask = torch.zeros(1, 1, 12, 14, dtype=torch.bool)
    mask[..., 2:10, 3:12] = True
    mask[..., 5, 6] = False  # a hole: its neighbours are edge pixels too
    got = _edge_weight(mask, 3.0)[0, 0]
    off = [(y, x) for y in range(12) for x in range(14) if not mask[0, 0, y, x]]
    for y in range(12):
        for x in range(14):
            if not mask[0, 0, y, x]:
                continue
            d = min(math.hypot(y - a, x - b) for a, b in off)
            assert float(got[y, x]) == pytest.approx(0.25 + 0.75 * min(max((d - 1.0) / 3.0, 0.0), 1.0), abs=1e-3)


def test_edge_band_weights_the_pixel_terms(setup):
    """With edge weights the pixel terms are weighted means: a uniform weight changes nothing."""
    t, truth, obs = setup
    verts = truth + torch.tensor([0.0, 0.0, 0.03])
    x = _inputs(t, obs, verts, None)
    fns = {term.name: term.fn for term in TERMS}
    base = float(fns["depth"](x))
    x2 = _inputs(t, obs, verts, None)
    x2.images["edge_weight"] = torch.full_like(obs.depth[None], 0.5)
    assert float(fns["depth"](x2)) == pytest.approx(base, rel=1e-6)
    s = RefineSettings(edge_band=2.0, iterations=3)
    assert refine(obs, t, verts, s).iterations == 3
