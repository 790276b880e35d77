"""The Gauss-Newton refinement of a tracked frame: its sparse algebra against dense references, its
fixed point, what it recovers on exact renders (with and without colour), and its bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import sft
from sft.refine.gauss_newton import GaussNewtonSettings, _Structure, _System, gauss_newton
from sft.render import render_template


@pytest.fixture(scope="module")
def sheet():
    """(template, observe): a 2 x 3 textured sheet seen obliquely at 64 x 64; ``observe(v)``
    renders vertices ``v`` exactly into an observation."""
    t = sft.Template.grid(2.0, 3.0, 9, 13, texture_px_per_unit=48)
    camera = sft.Camera.look_at(eye=(0.3, -3.5, 5.0), target=(0.0, 0.0, 0.2), width=64, height=64, fov_deg=45.0)

    def observe(v):
        r = render_template(t, camera, v)
        return sft.Observation(rgb=r.rgb[0], depth=r.depth[0], normals=r.normals[0], mask=r.mask[0], camera=camera)

    return t, observe


def _error(v, truth) -> float:
    return float((v - truth).norm(dim=-1).mean())


def _dense(band: np.ndarray) -> np.ndarray:
    """A symmetric matrix from LAPACK's lower band form."""
    n = band.shape[1]
    out = np.zeros((n, n))
    for k in range(len(band)):
        i = np.arange(k, n)
        out[i, i - k] = band[k, : n - k]
        out[i - k, i] = band[k, : n - k]
    return out


def test_normal_equations_against_a_dense_jacobian(sheet):
    """Each term's banded ``J^T J`` and ``J^T r``, against a dense Jacobian built row by row
    (each residual's derivative in each vertex coordinate), and the step against a dense solve."""
    t, _ = sheet
    rng = np.random.default_rng(2)
    structure = _Structure(t)
    nv, faces = t.num_verts, t.faces.numpy()
    system = _System(structure)
    rows, res = [], []

    def row(entries):  # {(vertex, coordinate): value} -> a dense Jacobian row
        out = np.zeros(3 * nv)
        for (v, d), value in entries.items():
            out[3 * v + d] += value
        return out

    # a point-to-plane term on 5 surface points of random faces
    n = 5
    corners = faces[rng.choice(len(faces), n)]
    coefs = rng.dirichlet(np.ones(3), size=n)
    dirs = rng.normal(size=(n, 1, 3))
    resid = rng.normal(size=(n, 1))
    weights = rng.uniform(0.5, 1.0, n)
    system.add_rows("plane", corners, coefs, dirs, resid, weights, 4.0)
    for i in range(n):
        s = math.sqrt(4.0 / n) * weights[i]
        rows.append(row({(corners[i, c], d): s * coefs[i, c] * dirs[i, 0, d] for c in range(3) for d in range(3)}))
        res.append(s * resid[i, 0])
    # a point-to-point term on 4 surface points (x, y and z each a residual), in units of 2
    n = 4
    corners = faces[rng.choice(len(faces), n)]
    coefs = rng.dirichlet(np.ones(3), size=n)
    diff = rng.normal(size=(n, 3))
    weights = rng.uniform(0.5, 1.0, n)
    system.add_points("points", corners, coefs, diff, weights, 3.0, 2.0)
    for i in range(n):
        s = math.sqrt(3.0 / n) * weights[i]
        for d in range(3):
            rows.append(row({(corners[i, c], d): s * coefs[i, c] / 2.0 for c in range(3)}))
            res.append(s * diff[i, d])
    # the bending term: the Laplacian of a displacement, in units of 2
    lap_matrix = structure.lap.toarray()
    lap = rng.normal(size=(nv, 3))
    system.add_laplacian("bending", lap, 5.0, 2.0)
    for v in range(nv):
        for d in range(3):
            entries = {(c, d): math.sqrt(5.0 / nv) * lap_matrix[v, c] / 2.0 for c in np.nonzero(lap_matrix[v])[0]}
            rows.append(row(entries))
            res.append(math.sqrt(5.0 / nv) * lap[v, d] / 2.0)

    j, r = np.stack(rows), np.array(res)
    order = np.argsort(structure.rank)  # vertex at each place
    coords = (3 * order[:, None] + np.arange(3)).ravel()  # original coordinate at each place
    assert np.allclose(_dense(system.matrix_band()), (j.T @ j)[np.ix_(coords, coords)])
    assert np.allclose(system.grad, (j.T @ r)[coords])
    assert sum(system.costs.values()) == pytest.approx(float(r @ r))
    # the damped step against a dense solve
    h = j.T @ j
    diag = np.diag(h)
    h_damped = h + np.diag(1e-3 * diag + 1e-9 * diag.max())
    assert np.allclose(system.solve(1e-3).ravel(), -np.linalg.solve(h_damped, j.T @ r), atol=1e-8)


def test_the_vertex_order_makes_a_narrow_band(sheet):
    t, _ = sheet
    structure = _Structure(t)
    assert sorted(structure.rank) == list(range(t.num_verts))
    # a 9 x 13 grid: the two-ring spans two grid rows of 9, so a band of about 2 x 9 vertices
    assert structure.width <= 2 * 9 + 2


def test_the_structures_laplacian_against_the_one_ring_mean(sheet):
    t, _ = sheet
    v = t.verts.double().numpy() + np.random.default_rng(3).normal(scale=0.1, size=t.verts.shape)
    lap = _Structure(t).lap @ v
    idx, mask = (a.numpy() for a in t.neighbors)
    for i in (0, 5, 40, t.num_verts - 1):  # a corner, an edge, an inner and the last vertex
        ring = idx[i][mask[i]]
        assert np.allclose(lap[i], v[i] - v[ring].mean(0))


def test_the_truth_is_a_fixed_point(sheet):
    t, observe = sheet
    truth = t.verts + torch.tensor([0.1, 0.05, 0.02])
    out = gauss_newton(observe(truth), t, truth)
    assert _error(out.vertices, truth) < 2e-3
    assert out.vertices.dtype == truth.dtype and out.vertices.shape == truth.shape


@pytest.mark.parametrize("colour", [True, False])
def test_recovers_a_moved_and_bent_sheet(sheet, colour):
    """From the last frame's shape, a few steps reach the next one: the sheet slid, turned and
    its far end lifted. With colour the optical flow sees the slide; without it the silhouette does."""
    t, observe = sheet
    start = t.verts + torch.tensor([0.0, 0.0, 0.02])
    a = 0.04
    rot = torch.tensor([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
    truth = start @ rot.T + torch.tensor([0.08, -0.05, 0.0])
    y = truth[:, 1] - truth[:, 1].min()
    truth[:, 2] += 0.15 * (y / y.max()) ** 2  # a gentle lift of the far end (a bend, nearly isometric)
    obs = observe(truth)
    if not colour:
        obs = obs.without_rgb()
    out = gauss_newton(obs, t, start, GaussNewtonSettings(steps=6, max_steps=6))
    before, after = _error(start, truth), _error(out.vertices, truth)
    assert after < 0.35 * before, (before, after)
    assert out.evaluations == 6  # a ray cast a step (the flow shades the first step's)
    assert len(out.costs) == 6 and ("flow" in out.costs[0]) == colour


def test_a_start_far_from_its_answer_gets_more_steps(sheet):
    """The first step's mean move decides: from the truth it is tiny and ``steps`` are made;
    from a start 0.1 units off (0.05 shorter sides) ``max_steps``, which end nearer the truth."""
    t, observe = sheet
    truth = t.verts + torch.tensor([0.0, 0.0, 0.02])
    obs = observe(truth)
    s = GaussNewtonSettings(steps=3, max_steps=8, far=0.005)
    assert len(gauss_newton(obs, t, truth, s).costs) == 3
    start = truth + torch.tensor([0.1, 0.0, 0.0])
    more = gauss_newton(obs, t, start, s)
    fewer = gauss_newton(obs, t, start, GaussNewtonSettings(steps=3, max_steps=3))
    assert len(more.costs) == 8 and len(fewer.costs) == 3
    assert _error(more.vertices, truth) < 0.9 * _error(fewer.vertices, truth)
    # max_steps at most steps: always steps
    assert len(gauss_newton(obs, t, start, GaussNewtonSettings(steps=4, max_steps=2)).costs) == 4


def test_given_hits_replace_the_first_ray_cast(sheet):
    """The start's ray hits, cast by the caller, give the same steps without the first cast."""
    from sft.render.raycast import raycast_hits

    t, observe = sheet
    truth = t.verts + torch.tensor([0.0, 0.0, 0.02])
    start = truth + torch.tensor([0.05, -0.03, 0.0])
    obs = observe(truth)
    s = GaussNewtonSettings(steps=3, max_steps=3)
    plain = gauss_newton(obs, t, start, s)
    given = gauss_newton(obs, t, start, s, hits=raycast_hits(start, t.faces, obs.camera))
    assert torch.equal(plain.vertices, given.vertices)
    assert given.evaluations == plain.evaluations - 1
    with pytest.raises(ValueError, match="hits are of a"):
        gauss_newton(obs, t, start, s, hits=raycast_hits(start, t.faces, obs.camera.scaled(0.5, width=32, height=32)))


def test_the_depth_term_outweighs_the_temporal_prior(sheet):
    """A prior (and start) 0.01 above the observed sheet: the depth term brings it down, against
    the temporal term's pull to the prior; what is left is in the image plane, a tenth of this
    64 x 64 image's pixel (0.08 units at the sheet)."""
    t, observe = sheet
    truth = t.verts + torch.tensor([0.0, 0.0, 0.02])
    prior = truth + torch.tensor([0.0, 0.0, 0.01])
    out = gauss_newton(observe(truth), t, prior, GaussNewtonSettings(steps=4), prior=prior)
    assert abs(float((out.vertices - truth)[:, 2].mean())) < 0.05 * 0.01
    assert _error(out.vertices, truth) < 0.01


def test_bad_input(sheet):
    t, observe = sheet
    obs = observe(t.verts)
    with pytest.raises(sft.InputError, match="init_vertices must have the template's shape"):
        gauss_newton(obs, t, t.verts[:-1])
    with pytest.raises(sft.InputError, match="prior must have"):
        gauss_newton(obs, t, t.verts, prior=t.verts[:3])
    with pytest.raises(sft.InputError, match="settings must be a GaussNewtonSettings"):
        gauss_newton(obs, t, t.verts, {"steps": 2})
    for bad in ({"steps": 0}, {"depth": -1.0}, {"damping": 0.0}, {"max_points": 0}, {"associate_every": 0},
                {"max_steps": 0}, {"far": 0.0}):
        with pytest.raises(sft.InputError):
            GaussNewtonSettings(**bad)
    s = GaussNewtonSettings(steps=3, bending=5.0)
    assert GaussNewtonSettings.from_dict(s.to_dict()) == s
