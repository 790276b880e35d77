from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import sft
from sft.classical.folds import (PlanarMotion, fit_planar_motions, fold_candidates, fold_line_starts, fold_starts,
                                 landmark_inliers, symmetric_relabelings)
from sft.geometry.correspondences import Matches


def _rot(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])


@pytest.fixture(scope="module")
def template():
    return sft.Template.grid(2.0, 3.0, 9, 13, texture_px_per_unit=32)


def _folded(template, motion: PlanarMotion, line_y: float, lift: float = 0.04) -> torch.Tensor:
    """The template folded flat along y = line_y (the part above turned over onto the rest), then
    moved by ``motion``: the shape that :func:`fold_starts` builds."""
    xy = template.verts[:, :2].double().numpy()
    on_flap = xy[:, 1] > line_y
    folded = np.where(on_flap[:, None], np.stack([xy[:, 0], 2 * line_y - xy[:, 1]], 1), xy)
    z = np.where(on_flap, motion.height + lift, motion.height)
    return torch.as_tensor(np.concatenate([motion.apply(folded), z[:, None]], 1), dtype=torch.float32)


def _matches(template, verts: torch.Tensor, n: int, seed: int, outliers: int = 0) -> Matches:
    """n exact texture matches on the shape ``verts`` (mirrored where the surface is turned over),
    plus ``outliers`` matches whose observed points are random."""
    rng = np.random.default_rng(seed)
    faces = rng.integers(0, len(template.faces), n + outliers)
    bary = rng.dirichlet(np.ones(3), n + outliers)
    corners = template.faces.numpy()[faces]
    v = verts.double().numpy()
    points = np.einsum("mk,mkd->md", bary, v[corners])
    points[n:, :2] += rng.uniform(-1.5, 1.5, (outliers, 2))
    # A face is turned over when its winding flips seen from above.
    e1, e2 = v[corners[:, 1]] - v[corners[:, 0]], v[corners[:, 2]] - v[corners[:, 0]]
    mirrored = (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]) < 0
    return Matches(np.zeros((n + outliers, 2)), faces, bary, points, mirrored)


def test_fit_planar_motions_recovers_a_base_and_a_flap():
    rng = np.random.default_rng(1)
    p = rng.uniform(-2, 2, (30, 2))
    base = (_rot(30.0), np.array([0.5, -0.2]))
    flap = (_rot(-50.0), np.array([1.0, 2.0]))
    flip = np.diag([1.0, -1.0])
    q = np.zeros((30, 3))
    q[:20, :2] = p[:20] @ base[0].T + base[1]
    q[20:27, :2] = p[20:27] @ (flap[0] @ flip).T + flap[1]
    q[27:, :2] = rng.uniform(-5, 5, (3, 2))  # outliers
    mirrored = np.arange(30) >= 20
    motions = fit_planar_motions(p, q, mirrored, tolerance=0.05)
    assert len(motions) == 2
    first, second = motions
    assert not first.mirrored and second.mirrored
    np.testing.assert_allclose(first.rotation, base[0], atol=1e-9)
    np.testing.assert_allclose(second.translation, flap[1], atol=1e-9)
    assert set(first.inliers) == set(range(20)) and set(second.inliers) == set(range(20, 27))


def test_fit_planar_motions_bad_input():
    with pytest.raises(ValueError, match=r"p \(M, 2\)"):
        fit_planar_motions(np.zeros((4, 3)), np.zeros((4, 3)), np.zeros(4, bool), tolerance=0.1)
    with pytest.raises(ValueError, match="tolerance"):
        fit_planar_motions(np.zeros((4, 2)), np.zeros((4, 3)), np.zeros(4, bool), tolerance=0.0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fold_starts_rebuild_a_flat_fold(template, seed):
    motion = PlanarMotion(_rot(20.0 + 40 * seed), np.array([0.3, -0.4]), False, 0.01, np.zeros(0, np.int64))
    truth = _folded(template, motion, line_y=0.6)
    matches = _matches(template, truth, 25, seed, outliers=4)
    starts = fold_starts(matches, template)
    errors = [float((s - truth).norm(dim=1).mean()) for s in starts]
    assert len(starts) >= 2
    assert errors[0] > 0.3  # the base motion alone leaves the flap unfolded
    assert min(errors) < 0.03
    best = starts[int(np.argmin(errors))]
    tol = 0.05 * template.shorter_side
    assert landmark_inliers(best, matches, template, tol) >= 25 > landmark_inliers(starts[0], matches, template, tol)


def test_fold_starts_without_matches(template):
    empty = Matches(np.zeros((0, 2)), np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, bool))
    assert fold_starts(empty, template) == []
    with pytest.raises(TypeError, match="Matches"):
        fold_starts(np.zeros((3, 3)), template)


def test_fold_line_starts_find_the_fold_from_the_silhouette(template, top_camera, observe):
    identity = PlanarMotion(np.eye(2), np.zeros(2), False, 0.0, np.zeros(0, np.int64))
    truth = _folded(template, identity, line_y=0.5)
    obs = observe(template, truth, top_camera)
    flat = template.verts
    starts = fold_line_starts(obs, template, identity, None)
    assert len(starts) == 2
    best = min(float((s - truth).norm(dim=1).mean()) for s in starts)
    assert best < 0.1 < 0.5 * float((flat - truth).norm(dim=1).mean())


def test_symmetric_relabelings(template):
    turned = symmetric_relabelings(template.verts, template)
    assert len(turned) == 3  # half turn and the two mirror lines of a rectangle
    rest = {tuple(np.round(v, 6)) for v in template.verts.numpy()}
    for v in turned:
        assert {tuple(np.round(x, 6)) for x in v.numpy()} == rest  # the same vertices, renamed
        assert float((v - template.verts).norm(dim=1).max()) > 1.0
    twice = symmetric_relabelings(turned[0], template)[0]  # half turn twice: every vertex back
    torch.testing.assert_close(twice, template.verts)
    bent = template.verts.clone()
    bent[:, 2] = bent[:, 0] ** 2
    assert symmetric_relabelings(template.verts, sft.Template(bent, template.faces, template.uvs, template.texture)) == []


def test_fold_candidates_names_and_shapes(template, top_camera, observe):
    identity = PlanarMotion(np.eye(2), np.zeros(2), False, 0.0, np.zeros(0, np.int64))
    truth = _folded(template, identity, line_y=0.5)
    obs = observe(template, truth, top_camera)
    matches = _matches(template, truth, 20, 0)
    candidates = fold_candidates(obs, template, template.verts, matches)
    names = [n for n, _ in candidates]
    assert len(set(names)) == len(names)
    assert {"symmetry-0", "pieces-0", "fold-0-0", "flat-1"} <= set(names) and "flat-0" not in names  # flat-0 is pieces-0
    assert all(v.shape == template.verts.shape for _, v in candidates)
    best = min(float((v - truth).norm(dim=1).mean()) for _, v in candidates)
    assert best < 0.05


def test_a_template_that_is_not_flat_gets_no_fold_starts(template, top_camera, observe):
    bent_verts = template.verts.clone()
    bent_verts[:, 2] = 0.1 * bent_verts[:, 0] ** 2
    bent = sft.Template(bent_verts, template.faces, template.uvs, template.texture)
    obs = observe(bent, bent_verts, top_camera)
    matches = _matches(bent, bent_verts, 10, 0)
    assert fold_candidates(obs, bent, bent_verts, matches) == []
    with pytest.raises(ValueError, match="flat template"):
        fold_starts(matches, bent)
    identity = PlanarMotion(np.eye(2), np.zeros(2), False, 0.0, np.zeros(0, np.int64))
    with pytest.raises(ValueError, match="flat template"):
        fold_line_starts(obs, bent, identity)
