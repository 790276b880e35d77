"""As-rigid-as-possible regularised non-rigid ICP (``arap-icp``).

Alternates closest-point correspondences with an ARAP solve (Sorkine and Alexa's local/global
scheme): per-vertex rotations ``R_i`` fitted by SVD, then one sparse linear least-squares solve for
all vertices, minimising (each term a mean over its pairs, lengths divided by the shorter side ``s``)

    w_data  mean_{i visible} (n_i . (X_i - c_i))^2    nearest observed point c_i (normal n_i) of each visible vertex
  + w_cover mean_{p observed} ||S_p(X) - p||^2        each observed point to its closest surface point
  + w_arap  mean_{(i,j) edges} ||(X_i - X_j) - R_i (Xr_i - Xr_j)||^2
  + w_land  mean_{m gated} ||sum_k b_mk X_{f_m k} - Q_m||^2   texture matches (landmarks)
  + w_prior mean_{i hidden} ||X_i - X0_i||^2         hidden vertices stay near the start

``Xr`` the template's rest shape, ``X0`` the start. Data terms use only what the camera can see
(visibility from the exact render of the current estimate), so the hidden side is held by ARAP and
the weak prior rather than dragged onto the visible surface. The visible vertices are point-to-plane
(point-to-point would pin a sheet that must slide to its place) while the observed points pull
point-to-point on their nearest vertices, which, with the landmarks, stops the sliding (point-to-plane
alone lets a flat cloth slide freely). Landmarks whose residual exceeds a gate are dropped for
that iteration (one wrong texture match must not tear the surface). The table is a half-space:
vertices are projected onto z >= 0 after each solve.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import torch
from scipy.sparse.linalg import spsolve
from scipy.spatial import cKDTree

from sft.classical.settings import ArapSettings
from sft.geometry.correspondences import Matches, barycentric_matrix
from sft.result import FitResult
from sft.observation import Observation
from sft.template import Template

__all__ = ["arap_icp", "estimate_arap_icp"]


def _rotations(rest: np.ndarray, cur: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """(V, 3, 3) rotations best mapping each vertex's rest edges onto its current ones (Kabsch)."""
    v = len(rest)
    both = np.concatenate([edges, edges[:, ::-1]])
    er = rest[both[:, 0]] - rest[both[:, 1]]
    ec = cur[both[:, 0]] - cur[both[:, 1]]
    cov = np.zeros((v, 3, 3))
    np.add.at(cov, both[:, 0], er[:, :, None] * ec[:, None, :])
    u, _, vt = np.linalg.svd(cov)
    det = np.sign(np.linalg.det(np.einsum("vij,vjk->vik", vt.transpose(0, 2, 1), u.transpose(0, 2, 1))))
    fix = np.ones((v, 3))
    fix[:, 2] = det
    return np.einsum("vji,vj,vkj->vik", vt, fix, u)  # R = V diag(1, 1, det) U^T


def _selection(idx: np.ndarray, num_verts: int) -> sp.csr_matrix:
    """(len(idx), V) rows picking the vertices ``idx``."""
    return sp.csr_matrix((np.ones(len(idx)), (np.arange(len(idx)), idx)), shape=(len(idx), num_verts))


def _pair_rows(b: sp.csr_matrix, targets: np.ndarray, normals: np.ndarray | None, x: np.ndarray, slide: float,
               weight: float) -> tuple[sp.csr_matrix, np.ndarray]:
    """Least-squares rows (over the 3V flattened unknowns) pulling the points ``b @ X`` to ``targets``.

    A pair whose residual is (nearly) along the target's normal pulls point-to-plane: the surface
    may slide along itself there. A pair whose residual has a tangential part above ``slide`` (the
    target lies beyond the surface's edge, or the surface beyond the observed cloth's) pulls
    point-to-point: that is what moves a sheet to its place. Point-to-point everywhere would pin
    a sliding sheet (its interior pairs resist every tangential step; ICP then crawls), and
    point-to-plane everywhere would let it slide freely.
    """
    n_pairs, v = b.shape
    scale = np.sqrt(weight / max(n_pairs, 1))
    i3 = sp.identity(3, format="csr")
    if normals is None:
        return scale * sp.kron(b, i3), scale * targets.reshape(-1)
    resid = b @ x - targets
    tangential = resid - (resid * normals).sum(1, keepdims=True) * normals
    p2p = np.linalg.norm(tangential, axis=1) > slide
    rows, rhs = [], []
    if p2p.any():
        rows.append(sp.kron(b[p2p], i3))
        rhs.append(targets[p2p].reshape(-1))
    if (~p2p).any():
        bp, n = b[~p2p].tocoo(), normals[~p2p]
        # row k: sum_j b_kj n_k . X_j
        data = (bp.data[:, None] * n[bp.row]).reshape(-1)
        cols = (3 * bp.col[:, None] + np.arange(3)).reshape(-1)
        rows.append(sp.csr_matrix((data, (np.repeat(bp.row, 3), cols)), shape=(int((~p2p).sum()), 3 * v)))
        rhs.append((n * targets[~p2p]).sum(1))
    return scale * sp.vstack(rows).tocsr(), scale * np.concatenate(rhs)


def _closest_surface_points(verts: np.ndarray, faces: np.ndarray, points: np.ndarray) -> sp.csr_matrix:
    """(P, V) barycentric rows: the closest point of the mesh to each query point (Open3D).

    Exact closest points, not the nearest vertex or sample: with a quantised target a shifted sheet
    stalls in a false minimum.
    """
    from sft._open3d import o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(verts.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    ans = scene.compute_closest_points(o3d.core.Tensor(points.astype(np.float32)))
    fid = ans["primitive_ids"].numpy().astype(np.int64)
    uv = ans["primitive_uvs"].numpy().astype(np.float64)
    bary = np.stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], 1)
    return barycentric_matrix(faces[fid], bary, len(verts))


# ----------------------------------------------------------------- set-up, once per fit


def _cover_points(points: np.ndarray, normals: np.ndarray | None, max_points: int) -> tuple[np.ndarray, np.ndarray | None]:
    """Every k-th observed point (P', 3) and its normal (P', 3) or None, with k = max(1, P // max_points)."""
    step = max(1, len(points) // max_points)
    return points[::step], None if normals is None else normals[::step]


def _slide_length(tree: cKDTree, points: np.ndarray) -> float:
    """1.5 times the median nearest-neighbour spacing of the first 2000 ``points`` (P, 3) in ``tree``.

    A pair whose residual has a tangential part beyond this pulls point-to-point (see :func:`_pair_rows`).
    """
    return 1.5 * float(np.median(tree.query(points[: 2000], k=2)[0][:, 1]))


def _edge_differences(edges: np.ndarray, num_verts: int) -> tuple[np.ndarray, sp.csr_matrix]:
    """The directed edges (2E, 2) (each edge of ``edges`` (E, 2) both ways) and the (2E, V) matrix
    whose row e gives ``X_i - X_j`` for directed edge e = (i, j)."""
    both = np.concatenate([edges, edges[:, ::-1]])
    ne = len(both)
    d = sp.csr_matrix((np.r_[np.ones(ne), -np.ones(ne)], (np.r_[np.arange(ne), np.arange(ne)], np.r_[both[:, 0], both[:, 1]])),
                      shape=(ne, num_verts))
    return both, d


def _landmarks(matches: Matches | None, faces: np.ndarray, num_verts: int) -> tuple[Matches | None, sp.csr_matrix | None]:
    """The matches with depth and their (M, V) barycentric rows; (None, None) when there are none."""
    if matches is not None and len(matches) and matches.has_depth.any():
        land = matches.subset(matches.has_depth)
        return land, land.barycentric_matrix(faces, num_verts)
    return None, None


# ----------------------------------------------------------------- one iteration


def _visible_mask(obs: Observation, template: Template, x: np.ndarray) -> np.ndarray:
    """(V,) bool: the vertices of ``x`` (V, 3) whose faces show in the exact render from ``obs.camera``."""
    from sft.geometry.surface import visible_vertices
    from sft.render.raycast import render_template

    render = render_template(template, obs.camera, torch.from_numpy(x).float())
    return visible_vertices(render.face_ids[0], template.faces, len(x)).numpy()


def _data_pairs(tree: cKDTree, x: np.ndarray, vis: np.ndarray, max_distance: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest observed point of each visible vertex ``vis`` of ``x`` (V, 3), kept when nearer than ``max_distance``.

    Returns the kept vertex indices (K,), the indices (K,) of their points in ``tree`` and their distances (K,).
    """
    dist, nn = tree.query(x[vis])
    keep = dist < max_distance
    return vis[keep], nn[keep], dist[keep]


def _arap_rows(d: sp.csr_matrix, both: np.ndarray, rot: np.ndarray, rest_e: np.ndarray,
               weight: float) -> tuple[sp.spmatrix, np.ndarray]:
    """Rows of the ARAP term: ``(X_i - X_j) - R_i (Xr_i - Xr_j)`` for each directed edge (i, j).

    ``d`` and ``both`` from :func:`_edge_differences`, ``rot`` (V, 3, 3) from :func:`_rotations`,
    ``rest_e`` (2E, 3) the rest edge vectors ``Xr_i - Xr_j``; scaled to a mean over the edges.
    """
    ne = len(both)
    target = np.einsum("eij,ej->ei", rot[both[:, 0]], rest_e)
    i3 = sp.identity(3, format="csr")
    return np.sqrt(weight / ne) * sp.kron(d, i3), np.sqrt(weight / ne) * target.reshape(-1)


def _landmark_rows(b_land: sp.csr_matrix, targets: np.ndarray, x: np.ndarray, max_residual: float,
                   weight: float) -> tuple[sp.spmatrix | None, np.ndarray | None, int]:
    """Point-to-point rows pulling the matched surface points ``b_land @ X`` to ``targets`` (M, 3).

    Only the landmarks whose residual on ``x`` (V, 3) is below ``max_residual`` count. Returns the
    rows and right-hand side (None when no landmark passes) and how many passed.
    """
    resid = np.linalg.norm(b_land @ x - targets, axis=1)
    ok = resid < max_residual
    n_land = int(ok.sum())
    if not n_land:
        return None, None, 0
    i3 = sp.identity(3, format="csr")
    return np.sqrt(weight / n_land) * sp.kron(b_land[ok], i3), np.sqrt(weight / n_land) * targets[ok].reshape(-1), n_land


def _prior_rows(hidden: np.ndarray, x0: np.ndarray, weight: float) -> tuple[sp.spmatrix, np.ndarray]:
    """Rows holding the (non-empty) vertices ``hidden`` at their start ``x0`` (V, 3), as a mean over them."""
    i3 = sp.identity(3, format="csr")
    scale = np.sqrt(weight / len(hidden))
    return scale * sp.kron(_selection(hidden, len(x0)), i3), scale * x0[hidden].reshape(-1)


def _damping_rows(x: np.ndarray, weight: float) -> tuple[sp.csr_matrix, np.ndarray]:
    """Rows pulling every vertex to its current position ``x`` (V, 3), as a mean over the vertices.

    Levenberg-Marquardt style damping: the switch between point-to-plane and point-to-point pairs
    otherwise makes the edges oscillate.
    """
    v = len(x)
    return np.sqrt(weight / v) * sp.identity(3 * v, format="csr"), np.sqrt(weight / v) * x.reshape(-1)


def _solve(rows: list, rhs: list, x: np.ndarray) -> np.ndarray:
    """(V, 3) least-squares solution of the stacked rows (over the 3V unknowns ``3 * vertex + axis``).

    Solved by the normal equations; a tiny Tikhonov term towards ``x`` (V, 3) keeps the system
    definite when the data leave a direction free.
    """
    v = len(x)
    a = sp.vstack(rows).tocsr()
    b = np.concatenate(rhs)
    lhs = (a.T @ a + 1e-9 * sp.identity(3 * v)).tocsc()
    return np.asarray(spsolve(lhs, a.T @ b + 1e-9 * x.reshape(-1))).reshape(v, 3)


def arap_icp(
    obs: Observation,
    template: Template,
    init: torch.Tensor,
    points: np.ndarray,
    *,
    normals: np.ndarray | None = None,
    matches: Matches | None = None,
    iterations: int = 15,
    w_data: float = 1.0,
    w_cover: float = 1.0,
    w_arap: float = 1.0,
    w_land: float = 1.0,
    w_prior: float = 0.01,
    gate: float = 0.25,
    landmark_gate: float = 0.1,
    max_cover_points: int = 1500,
    w_step: float = 0.1,
    tol: float = 1e-4,
) -> tuple[np.ndarray, list[dict]]:
    """Refine ``init`` (V, 3) towards the observed ``points`` (P, 3, world).

    With the points' ``normals`` (P, 3) the visible-vertex term is point-to-plane, else point-to-point.

    ``gate`` and ``landmark_gate`` are fractions of the shorter side. Returns the (V, 3) float64
    vertices and a per-iteration history (mean residuals, correspondence and landmark counts).
    """
    s = template.shorter_side
    rest = template.verts.double().numpy()
    x0 = init.double().cpu().numpy()
    x = x0.copy()
    faces = template.faces.numpy()
    edges = template.edges.numpy()
    v = len(rest)
    tree = cKDTree(points)
    cover, cover_normals = _cover_points(points, normals, max_cover_points)
    slide = _slide_length(tree, points)
    both, d = _edge_differences(edges, v)
    rest_e = rest[both[:, 0]] - rest[both[:, 1]]
    land, b_land = _landmarks(matches, faces, v)
    history = []
    for _ in range(iterations):
        # Correspondences: visible vertices to observed points, observed points to the surface.
        visible = _visible_mask(obs, template, x)
        vis = np.nonzero(visible)[0]
        data_idx, data_nn, data_dist = _data_pairs(tree, x, vis, gate * s)
        b_cover = _closest_surface_points(x, faces, cover)
        rot = _rotations(rest, x, edges)

        # The rows of the linear system, term by term.
        r, q = _arap_rows(d, both, rot, rest_e, w_arap)
        rows, rhs = [r], [q]
        if len(data_idx):
            r, q = _pair_rows(_selection(data_idx, v), points[data_nn], None if normals is None else normals[data_nn], x, slide, w_data)
            rows.append(r)
            rhs.append(q)
        r, q = _pair_rows(b_cover, cover, cover_normals, x, slide, w_cover)
        rows.append(r)
        rhs.append(q)
        n_land = 0
        if land is not None:
            r, q, n_land = _landmark_rows(b_land, land.points, x, landmark_gate * s, w_land)
            if n_land:
                rows.append(r)
                rhs.append(q)
        hidden = np.nonzero(~visible)[0]
        if len(hidden):
            r, q = _prior_rows(hidden, x0, w_prior)
            rows.append(r)
            rhs.append(q)
        r, q = _damping_rows(x, w_step)
        rows.append(r)
        rhs.append(q)

        # The solve, then the table's half-space.
        x_new = _solve(rows, rhs, x)
        x_new[:, 2] = np.maximum(x_new[:, 2], 0.0)
        step = float(np.linalg.norm(x_new - x, axis=1).max()) / s
        x = x_new
        history.append({"data_pairs": int(len(data_idx)), "data_rms": float(np.sqrt((data_dist ** 2).mean())) if len(data_dist) else None,
                        "landmarks": n_land, "visible": int(len(vis)), "max_step": step})
        if step < tol:
            break
    return x, history


def estimate_arap_icp(obs: Observation, template: Template, settings: ArapSettings | None = None, *,
                      matches: Matches | None = None) -> FitResult:
    """Non-rigid ICP with an ARAP regulariser and gated texture landmarks
    (:class:`~sft.classical.settings.ArapSettings`), from ``convex-sft`` or ``rigid-icp``.

    ``matches``: precomputed :func:`~sft.classical.matching.texture_matches` (computed when None).
    Without depth the result fails and says so. A depth-only observation (``obs.has_rgb`` False) has
    no texture matches: no landmarks, and the start is ``rigid-icp`` (``convex-sft`` needs colour).
    """
    from sft.classical.convex import estimate_convex_sft
    from sft.classical.matching import texture_matches
    from sft.classical.rigid import estimate_rigid_icp
    from sft.pointcloud import observed_points

    s = ArapSettings() if settings is None else settings
    start = s.start
    observed = observed_points(obs)
    points, normals = observed.points.double().numpy(), observed.normals.double().numpy()
    if len(points) < 10:
        return FitResult(vertices=template.verts.clone(), method="arap-icp", success=False,
                         message=f"too few observed points with valid depth ({len(points)}); ARAP-ICP needs depth")
    matches = texture_matches(obs, template) if matches is None else matches
    use_convex = start == "convex-sft" and obs.has_rgb  # convex-sft needs colour
    init = estimate_convex_sft(obs, template, s.convex, matches=matches) if use_convex else None
    note = ""
    if init is None or not init:
        note = f" (convex-sft failed: {init.message})" if init is not None else ""
        init = estimate_rigid_icp(obs, template)
        if not init:
            return FitResult(vertices=template.verts.clone(), method="arap-icp", success=False, message=init.message)
    if not obs.has_rgb:
        note += f" (depth only: no texture matches, so no landmarks{' and no convex-sft start' if start == 'convex-sft' else ''})"
    x, history = arap_icp(obs, template, init.vertices, points, normals=normals, matches=matches, **s.icp_options())
    return FitResult(vertices=torch.from_numpy(x).float(), method="arap-icp",
                     message=f"{len(history)} ARAP-ICP iterations from {init.method}{note}",
                     info={"start": init.method, "start_info": init.info, "icp_history": history, "matches": len(matches)})
