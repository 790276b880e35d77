from __future__ import annotations

import math

import numpy as np
import scipy.sparse as sp
import torch
from scipy.spatial import cKDTree

import sft
from sft.classical.arap import (_arap_rows, _closest_surface_points, _cover_points, _damping_rows, _data_pairs,
                                _edge_differences, _landmark_rows, _landmarks, _pair_rows, _prior_rows, _rotations,
                                _selection, _slide_length, _solve, _visible_mask, arap_icp)
from sft.geometry.correspondences import Matches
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


def _residual(rows, rhs, x):
    return rows @ x.reshape(-1) - rhs


def _rotation_xz(a, b):
    rx = np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
    rz = np.array([[math.cos(b), -math.sin(b), 0], [math.sin(b), math.cos(b), 0], [0, 0, 1]])
    return rx @ rz


def test_cover_points_take_every_kth_point():
    points, normals = np.arange(30.0).reshape(10, 3), -np.arange(30.0).reshape(10, 3)
    cover, cover_normals = _cover_points(points, normals, 4)
    np.testing.assert_array_equal(cover, points[::2])
    np.testing.assert_array_equal(cover_normals, normals[::2])
    cover, cover_normals = _cover_points(points, None, 100)
    np.testing.assert_array_equal(cover, points)
    assert cover_normals is None


def test_slide_length_is_one_and_a_half_point_spacings():
    g = np.stack(np.meshgrid(np.arange(10) * 0.1, np.arange(8) * 0.1), -1).reshape(-1, 2)
    points = np.concatenate([g, np.zeros((len(g), 1))], 1)
    assert math.isclose(_slide_length(cKDTree(points), points), 0.15, rel_tol=1e-12)


def test_edge_differences_give_the_edge_vectors_both_ways():
    edges = np.array([[0, 1], [1, 2], [0, 2]])
    x = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 2.0, 1.0]])
    both, d = _edge_differences(edges, 3)
    np.testing.assert_array_equal(both, [[0, 1], [1, 2], [0, 2], [1, 0], [2, 1], [2, 0]])
    assert d.shape == (6, 3)
    np.testing.assert_array_equal(d @ x, x[both[:, 0]] - x[both[:, 1]])


def test_arap_rows_vanish_on_a_rotated_patch():
    t = sft.Template.grid(2.0, 3.0, 4, 5)
    rest, edges = t.verts.double().numpy(), t.edges.numpy()
    rot = _rotation_xz(0.4, -0.8)
    x = rest @ rot.T + np.array([0.3, -0.2, 1.0])
    both, d = _edge_differences(edges, len(rest))
    rest_e = rest[both[:, 0]] - rest[both[:, 1]]
    rows, rhs = _arap_rows(d, both, _rotations(rest, x, edges), rest_e, 2.0)
    assert rows.shape == (3 * len(both), 3 * len(rest))
    np.testing.assert_allclose(_residual(rows, rhs, x), 0.0, atol=1e-12)
    # at the rest shape with the same rotations, each row is sqrt(w / 2E) (e - R e) per edge vector e
    r = _residual(rows, rhs, rest).reshape(-1, 3)
    np.testing.assert_allclose(r, math.sqrt(2.0 / len(both)) * (rest_e - rest_e @ rot.T), atol=1e-12)


def test_closest_surface_points_reproduce_a_point_on_a_face():
    verts = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 0.0]])
    faces = np.array([[0, 1, 2], [2, 1, 3]])
    queries = np.array([[0.2, 0.3, 0.5], [0.7, 0.8, -0.25], [2.0, -1.0, 0.3]])
    b = _closest_surface_points(verts, faces, queries)
    assert b.shape == (3, 4)
    np.testing.assert_allclose(np.asarray(b.sum(1)).ravel(), 1.0, atol=1e-6)
    # above the face: its foot on the face; beyond the corner (1, 0, 0): that corner
    np.testing.assert_allclose(b @ verts, [[0.2, 0.3, 0.0], [0.7, 0.8, 0.0], [1.0, 0.0, 0.0]], atol=1e-6)


def test_pair_rows_point_to_point_without_normals():
    x = np.array([[0.0, 0.0, 0.0], [1.0, 2.0, 3.0], [5.0, 5.0, 5.0]])
    targets = np.array([[0.5, 0.0, 0.0], [1.0, 1.0, 1.0]])
    rows, rhs = _pair_rows(_selection(np.array([0, 1]), 3), targets, None, x, 0.1, 4.0)
    assert rows.shape == (6, 9)
    np.testing.assert_allclose(_residual(rows, rhs, x).reshape(-1, 3), math.sqrt(2.0) * (x[:2] - targets))


def test_pair_rows_switch_to_point_to_point_beyond_the_slide():
    x = np.zeros((2, 3))
    normals = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    # pair 0 is off along its normal (point-to-plane), pair 1 off sideways by more than the slide
    targets = np.array([[0.0, 0.0, 0.3], [0.5, 0.0, 0.2]])
    rows, rhs = _pair_rows(_selection(np.array([0, 1]), 2), targets, normals, x, 0.1, 2.0)
    assert rows.shape == (4, 6)
    np.testing.assert_allclose(_residual(rows, rhs, x), [-0.5, 0.0, -0.2, -0.3])
    moved = x + np.array([[0.7, -0.4, 0.3], [0.5, 0.0, 0.2]])
    np.testing.assert_allclose(_residual(rows, rhs, moved), 0.0, atol=1e-15)  # sliding along the plane is free


def test_data_pairs_keep_visible_vertices_near_a_point():
    points = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    x = np.array([[0.1, 0.0, 0.0], [0.9, 0.0, 0.0], [5.0, 0.0, 0.0], [0.0, 0.05, 0.0]])
    idx, nn, dist = _data_pairs(cKDTree(points), x, np.array([0, 1, 2]), 0.5)
    np.testing.assert_array_equal(idx, [0, 1])
    np.testing.assert_array_equal(nn, [0, 1])
    np.testing.assert_allclose(dist, [0.1, 0.1])


def test_landmarks_are_the_matches_with_depth():
    faces = np.array([[0, 1, 2]])
    m = Matches(pixels=np.zeros((2, 2)), faces=np.array([0, 0]), bary=np.array([[1.0, 0, 0], [0, 0.5, 0.5]]),
                points=np.array([[np.nan, np.nan, np.nan], [1.0, 2.0, 3.0]]), mirrored=np.zeros(2, bool))
    land, b = _landmarks(m, faces, 3)
    np.testing.assert_array_equal(land.points, [[1.0, 2.0, 3.0]])
    np.testing.assert_array_equal(b.toarray(), [[0.0, 0.5, 0.5]])
    assert _landmarks(None, faces, 3) == (None, None)
    assert _landmarks(m.subset(np.array([True, False])), faces, 3) == (None, None)


def test_landmark_rows_drop_landmarks_beyond_the_gate():
    x = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    b = _selection(np.array([0, 1]), 2)
    targets = np.array([[0.0, 0.1, 0.0], [3.0, 0.0, 0.0]])
    rows, rhs, n = _landmark_rows(b, targets, x, 0.5, 3.0)
    assert n == 1 and rows.shape == (3, 6)
    np.testing.assert_allclose(_residual(rows, rhs, x), [0.0, -math.sqrt(3.0) * 0.1, 0.0])
    assert _landmark_rows(b, targets, x, 0.01, 3.0) == (None, None, 0)


def test_prior_and_damping_rows_pull_towards_their_positions():
    x0 = np.arange(12.0).reshape(4, 3)
    x = x0 + 1.0
    rows, rhs = _prior_rows(np.array([1, 3]), x0, 0.5)
    assert rows.shape == (6, 12)
    np.testing.assert_allclose(_residual(rows, rhs, x), 0.5)  # sqrt(0.5 / 2) per coordinate
    rows, rhs = _damping_rows(x0, 4.0)
    assert rows.shape == (12, 12)
    np.testing.assert_allclose(_residual(rows, rhs, x), 1.0)  # sqrt(4 / 4)


def test_solve_matches_dense_least_squares():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(3, 3))
    a1, a2 = rng.normal(size=(10, 9)), rng.normal(size=(5, 9))
    b1, b2 = rng.normal(size=10), rng.normal(size=5)
    got = _solve([sp.csr_matrix(a1), sp.csr_matrix(a2)], [b1, b2], x)
    want = np.linalg.lstsq(np.vstack([a1, a2]), np.concatenate([b1, b2]), rcond=None)[0].reshape(3, 3)
    np.testing.assert_allclose(got, want, atol=1e-7)


def test_visible_mask_only_the_vertices_in_view(small_template):
    # a narrow camera above the centre sees only the faces around the centre vertex
    camera = sft.Camera.look_at(eye=(0.0, 0.0, 6.0), target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), width=32, height=32, fov_deg=4.0)
    x = small_template.verts.double().numpy()
    obs = sft.Observation(rgb=torch.zeros(3, 32, 32), depth=torch.zeros(1, 32, 32), normals=torch.zeros(3, 32, 32),
                          mask=torch.ones(1, 32, 32, dtype=torch.bool), camera=camera)
    visible = _visible_mask(obs, small_template, x)
    assert visible.shape == (len(x),) and visible.dtype == bool
    near = np.abs(x[:, :2]).max(1) < 0.6  # the centre vertex and its one-ring
    assert visible[np.argmin(np.linalg.norm(x, axis=1))] and not visible[~near].any()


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
