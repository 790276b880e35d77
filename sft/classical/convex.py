"""Inextensible shape-from-template as a second-order cone program (Salzmann and Fua style).

The unknowns are the world positions ``X`` (V, 3). With ``s`` the template's shorter side (every term
is divided by it, so the weights do not depend on units), the program is

    minimise    w_reproj sum_m ||r_m(X)|| + w_depth sum_m ||P_m(X) - Q_m|| + w_anchor sum_a ||X_a - q_a||
                - w_taut mean_e d_e . (X_i - X_j) / l_e  - w_far mean_i z_i(X)
    subject to  ||X_i - X_j|| <= l_ij  for every template edge (inextensibility),
                X_i,z >= 0                                    (the table half-space),

where ``P_m = sum_k b_mk X_{f_m k}`` is the m-th matched surface point, ``Q_m`` its back-projected
observed point (RGB-D mode only), ``(X_a, q_a)`` dense closest-point pairs with the observed points,
``d_e`` an edge's direction in a rigid placement, ``z_i`` a vertex's depth along the optical axis and
``r_m`` the reprojection residual written linearly in camera coordinates ``p = R P_m + t``:

    r_m = ((fx p_x + (cx - u_m) p_z) / fx, (fy p_y + (cy - v_m) p_z) / fy),

the image error of the match scaled by its depth (a length). The residual norms are slacks, not
hard bounds: a hard reprojection bound lets a depth maximisation push points off along their rays,
and an L1 sum shrugs off the matches that slipped through the geometric check. Something must make
the surface taut where no match holds it. Salzmann and Fua maximise depth (``w_far``); under an
oblique camera with the table in the way that slides the cloth's near edge towards the far one,
so by default the tautness term does it instead, pulling every edge to full length along its
direction in the rigid placement, and ``w_far`` is 0.
"""

from __future__ import annotations

import numpy as np
import torch

from sft.classical.matching import texture_matches
from sft.classical.settings import ConvexSettings
from sft.errors import InputError
from sft.geometry.correspondences import Matches
from sft.result import FitResult
from sft.observation import Observation
from sft.template import Template

__all__ = ["solve_convex_sft", "estimate_convex_sft"]



def solve_convex_sft(
    obs: Observation,
    template: Template,
    matches: Matches,
    *,
    use_depth: bool = True,
    w_reproj: float = 1.0,
    w_depth: float = 1.0,
    w_far: float = 0.1,
    anchors: tuple[np.ndarray, np.ndarray] | None = None,
    w_anchor: float = 0.1,
    reference: np.ndarray | None = None,
    w_taut: float = 1.0,
    table: bool = True,
) -> tuple[np.ndarray | None, dict]:
    """Solve the SOCP for given matches.

    ``anchors`` = (vertex indices (A,), world points (A, 3)) adds ``w_anchor sum_a ||X_a - q_a||``:
    the dense depth term (each visible vertex to its nearest observed point). ``reference`` (V, 3),
    a rigid placement of the template, adds the tautness term
    ``-w_taut mean_e d_e . (X_i - X_j) / l_e`` with ``d_e`` the edge's unit direction there.

    Returns:
        ``(X, info)``: (V, 3) float64 world positions (None when the solver did not reach an optimal
        or near-optimal point) and ``info`` with the solver status, objective and timing.
    """
    import cvxpy as cp

    faces = template.faces.numpy()
    num_verts = template.num_verts
    s = template.shorter_side
    edges = template.edges.numpy()
    rest = template.rest_edge_lengths.double().numpy()
    cam = obs.camera.to(dtype=torch.float64)
    rot = cam.world_to_camera[0, :3, :3].numpy()
    trans = cam.world_to_camera[0, :3, 3].numpy()
    k = cam.intrinsics[0].numpy()
    fx, fy, cx, cy = k[0, 0], k[1, 1], k[0, 2], k[1, 2]

    x = cp.Variable((num_verts, 3))
    b = matches.barycentric_matrix(faces, num_verts)
    p = b @ x @ rot.T + np.broadcast_to(trans, (len(matches), 3))  # matched points, camera frame
    u, v = matches.pixels[:, 0], matches.pixels[:, 1]
    r = cp.hstack([
        cp.reshape(p[:, 0] + cp.multiply((cx - u) / fx, p[:, 2]), (len(matches), 1), order="C"),
        cp.reshape(p[:, 1] + cp.multiply((cy - v) / fy, p[:, 2]), (len(matches), 1), order="C"),
    ])
    objective = w_reproj * cp.sum(cp.norm(r, 2, axis=1))
    has = matches.has_depth if use_depth else np.zeros(len(matches), bool)
    if has.any():
        sel = np.nonzero(has)[0]
        objective += w_depth * cp.sum(cp.norm(b[sel] @ x - matches.points[sel], 2, axis=1))
    if anchors is not None and len(anchors[0]):
        objective += w_anchor * cp.sum(cp.norm(x[anchors[0]] - anchors[1], 2, axis=1))
    if w_far:
        depth_axis = x @ rot[2] + trans[2]
        objective += -w_far * cp.sum(depth_axis) / num_verts
    if reference is not None and w_taut:
        d = reference[edges[:, 0]] - reference[edges[:, 1]]
        d /= np.linalg.norm(d, axis=1, keepdims=True).clip(min=1e-12)
        stretch = cp.sum(cp.multiply(x[edges[:, 0]] - x[edges[:, 1]], d / rest[:, None]), axis=1)
        objective += -w_taut * cp.sum(stretch) / len(edges)
    constraints = [cp.norm(x[edges[:, 0]] - x[edges[:, 1]], 2, axis=1) <= rest]
    if table:
        constraints.append(x[:, 2] >= 0)
    problem = cp.Problem(cp.Minimize(objective / s), constraints)
    try:
        problem.solve(solver=cp.CLARABEL)
    except cp.error.SolverError as exc:
        return None, {"status": "solver_error", "error": str(exc)}
    stats = problem.solver_stats
    info = {
        "status": problem.status,
        "objective": float(problem.value) if problem.value is not None else None,
        "solve_seconds": float(stats.solve_time) if stats and stats.solve_time is not None else None,
        "depth_matches": int(has.sum()),
    }
    if problem.status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) or x.value is None:
        return None, info
    return np.asarray(x.value, dtype=np.float64), info


def coarse_candidates(obs: Observation, template: Template) -> list[torch.Tensor]:
    """Rigid placements to vet matches against: rigid ICP from each rectangle symmetry (with depth)
    or the flat placements (without)."""
    from sft.pointcloud import observed_points
    from sft.classical.rigid import flat_placements, rigid_icp_candidates

    points = observed_points(obs, normals=False).points
    if len(points) >= 10:
        return [v for v, _, _ in rigid_icp_candidates(obs, template, points)]
    return flat_placements(obs, template)


def gate_matches(matches: Matches, obs: Observation, template: Template, candidates: list[torch.Tensor],
                 gate: float) -> tuple[Matches, int]:
    """Keep the matches that agree (within ``gate``, template units) with the rigid candidate that most
    of them agree with; returns the kept matches and that candidate's index.

    A match to the wrong place on the texture lets an inextensible surface fold to meet it at no
    cost to the others, so such outliers must go before the solve; a rigid pose (whose flips the
    matches also decide between) is close enough to tell them from a deformation.
    """
    has = matches.has_depth
    cam = obs.camera.to(dtype=torch.float64)
    best, best_keep = 0, np.zeros(len(matches), bool)
    for k, verts in enumerate(candidates):
        surf = matches.surface_points(verts.double().numpy(), template.faces.numpy())
        keep = np.zeros(len(matches), bool)
        if has.any():
            keep[has] = np.linalg.norm(surf[has] - matches.points[has], axis=1) < gate
        if (~has).any():
            # In the image: the gate's length seen at the candidate point's depth.
            pix = cam.project(torch.from_numpy(surf[~has])[None])[0].numpy()
            z = cam.world_to_camera_points(torch.from_numpy(surf[~has])[None])[0, :, 2].numpy()
            gate_px = gate * float(cam.intrinsics[0, 0, 0]) / np.clip(z, 1e-6, None)
            keep[~has] = np.linalg.norm(pix - matches.pixels[~has], axis=1) < gate_px
        if keep.sum() > best_keep.sum():
            best, best_keep = k, keep
    return matches.subset(best_keep), best


def dense_anchors(obs: Observation, template: Template, verts: np.ndarray, points: np.ndarray, gate: float,
                  *, max_points: int = 600):
    """(vertex indices (A,), targets (A, 3)): closest-point pairs between the mesh and the observed points.

    Both ways: each vertex visible in the exact render of ``verts`` to its nearest observed point
    (kept when closer than ``gate``), and each of up to ``max_points`` observed points to its nearest
    vertex, so that the surface must also *cover* what was seen (inextensibility alone lets it
    crumple short of the observed cloth's edges).
    """
    from scipy.spatial import cKDTree

    from sft.geometry.surface import visible_vertices
    from sft.render.raycast import render_template

    render = render_template(template, obs.camera, torch.from_numpy(verts).float())
    visible = visible_vertices(render.face_ids[0], template.faces, template.num_verts).numpy()
    idx = np.nonzero(visible)[0]
    dist, nn = cKDTree(points).query(verts[idx])
    ok = dist < gate
    step = max(1, len(points) // max_points)
    sub = points[::step]
    _, nearest_vertex = cKDTree(verts).query(sub)
    return np.concatenate([idx[ok], nearest_vertex]), np.concatenate([points[nn[ok]], sub])


def estimate_convex_sft(obs: Observation, template: Template, settings: ConvexSettings | None = None, *,
                        matches: Matches | None = None) -> FitResult:
    """Convex SfT from texture matches (:class:`~sft.classical.settings.ConvexSettings`).

    ``matches``: precomputed :func:`~sft.classical.matching.texture_matches` (computed when None).
    Too few matches, or an infeasible solve, give a failed result that says why.

    Raises:
        InputError: a depth-only observation (``obs.has_rgb`` False): the method stands on texture
            matches, which need the colour image.
    """
    if not obs.has_rgb:
        raise InputError("convex-sft needs colour: it fits texture matches found in the RGB image, and this "
                         "observation is depth-only (no rgb.png / --rgb); use a depth method such as arap-icp, "
                         "rigid-icp, optimize or hybrid")
    s = ConvexSettings() if settings is None else settings
    mode, min_matches, gate, dense_rounds = s.mode, s.min_matches, s.gate, s.dense_rounds
    w_reproj, w_depth, w_far, w_taut, w_anchor = s.w_reproj, s.w_depth, s.w_far, s.w_taut, s.w_anchor
    from sft.pointcloud import observed_points

    matches = texture_matches(obs, template) if matches is None else matches
    info = {"matches": len(matches), "match_counts": dict(matches.counts)}
    fail = lambda msg: FitResult(vertices=template.verts.clone(), method="convex-sft", success=False, message=msg, info=info)  # noqa: E731
    if len(matches) < min_matches:
        return fail(f"too few texture matches ({len(matches)} < {min_matches}; {matches.counts}); "
                    "a plain or unseen texture gives nothing to fit")
    if mode == "monocular":
        matches = Matches(matches.pixels, matches.faces, matches.bary, np.full_like(matches.points, np.nan),
                          matches.mirrored, matches.counts)
    coarse = coarse_candidates(obs, template)
    matches, candidate = gate_matches(matches, obs, template, coarse, gate * template.shorter_side)
    info.update(gated_matches=len(matches), coarse_candidate=candidate)
    if len(matches) < min_matches:
        return fail(f"too few texture matches agree with a rigid pose ({len(matches)} < {min_matches} after gating)")
    depth_matches = int(matches.has_depth.sum())
    if mode == "rgbd" and depth_matches < min_matches:
        return fail(f"mode 'rgbd' needs depth at >= {min_matches} matches, found {depth_matches} (is the depth missing?)")
    use_depth = mode == "rgbd" or (mode == "auto" and depth_matches >= min_matches)
    kwargs = {"use_depth": use_depth, "w_reproj": w_reproj, "w_depth": w_depth, "w_far": w_far, "w_anchor": w_anchor,
              "reference": coarse[candidate].double().numpy(), "w_taut": w_taut}
    x, solver = solve_convex_sft(obs, template, matches, **kwargs)
    rounds = []
    if use_depth and x is not None and dense_rounds > 0:
        points = observed_points(obs, normals=False).points.double().numpy()
        for _ in range(dense_rounds):
            anchors = dense_anchors(obs, template, x, points, gate * template.shorter_side)
            x_next, solver = solve_convex_sft(obs, template, matches, anchors=anchors, **kwargs)
            rounds.append({"anchors": len(anchors[0]), "status": solver.get("status")})
            if x_next is None:
                break
            x = x_next
    info.update(solver=solver, mode="rgbd" if use_depth else "monocular", dense_rounds=rounds)
    if x is None:
        return fail(f"SOCP solver ended with status {solver.get('status')!r}")
    note = "" if use_depth else " (monocular: no valid depth at the matches)"
    return FitResult(vertices=torch.from_numpy(x).float(), method="convex-sft",
                     message=f"SOCP {solver['status']} with {len(matches)} matches{note}", info=info)
