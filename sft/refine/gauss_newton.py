r"""A fast refinement for a frame that starts near its answer: Gauss-Newton on geometric residuals.

:func:`sft.refine.refine` minimises the renderer's image terms with L-BFGS: it reaches a fold from
a flat start, at the cost of a differentiable splat render and its backward pass per evaluation.
A tracked frame starts from the motion model's prediction, a few pixels from where the cloth is,
and there a linearised problem suffices. :func:`gauss_newton` solves, a few times, the normal
equations of a sparse least-squares problem in the vertex positions (3V unknowns), with the data
associated anew each time from one exact ray cast of the current estimate
(:func:`sft.render.raycast.raycast_hits`: which face, and where in it, each pixel sees):

- ``depth``, estimate to observation: at pixels where the estimate is drawn inside the observed
  mask with depth, the distance of the drawn surface point from the observed point along the
  observed normal (point-to-plane, projective association);
- ``silhouette``, both ways: a surface point drawn outside the observed mask is pulled to the
  nearest observed point; an observed point the estimate does not cover pulls the nearest drawn
  surface point (the Chamfer term's two directions, on the pixels where they disagree);
- ``flow``: optical-flow correspondences between the estimate's image (shaded from the step's ray
  hits, :func:`sft.render.raycast.grey_image`) and the observed colour image
  (:func:`sft.refine.flow.flow_matches`), found anew every ``flow_every`` steps; off for a
  depth-only observation;
- ``edge``: each edge's length against its rest length, ``L / L0 - 1``;
- ``bending``: the uniform Laplacian of the displacement from the prior (the shape's local detail
  is kept while it moves);
- ``temporal``: each vertex's distance from the prior;
- ``table``: a vertex below the table ``z = 0``.

Each term's cost is its weight times the mean of its squared residuals (lengths over the
template's shorter side), as in :mod:`sft.refine.losses`; the data terms are robust (Geman-McClure
weights, recomputed each step), so a wrong association pulls little. Each step solves
``(J^T J + damping diag(J^T J)) dx = -J^T r``, assembled directly in banded form (the vertices in
reverse Cuthill-McKee order, once per template) and factored by LAPACK's banded Cholesky; no
vertex moves more than ``max_step`` shorter sides in one step. ``steps`` steps are made, or
``max_steps`` where the first one moves the vertices far (``far``): a start far from its answer
converges over more steps, while near it further steps gain nothing.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np
import torch

from sft.errors import InputError
from sft.observation import Observation
from sft.settings import Settings, check_int, check_positive
from sft.template import Template

__all__ = ["GaussNewtonSettings", "GaussNewtonResult", "gauss_newton"]


@dataclass(frozen=True)
class GaussNewtonSettings(Settings):
    """Settings of :func:`gauss_newton`.

    Attributes:
        steps: Gauss-Newton steps (each one sparse solve).
        max_steps: the steps made instead when the first one moves the vertices by more than
            ``far`` (a start far from its answer, which converges over more steps; near its
            answer, further steps gain nothing); at most ``steps``: always ``steps``.
        far: that mean vertex move, in shorter sides (> 0).
        associate_every: the pixels' surface points (one exact ray cast) are found anew every
            this many steps; in between, the same surface points are followed as they move.
        depth, silhouette, flow, edge, bending, temporal, table: the terms' weights (>= 0; 0 turns
            a term off), each on the mean of its squared residuals in shorter sides.
        depth_scale, silhouette_scale, flow_scale: the Geman-McClure scales of the data terms, in
            shorter sides: a residual much larger than its scale pulls little.
        max_points: at most this many pixels a data term takes per step (a seeded subset).
        max_flow: at most this many flow correspondences.
        flow_every: the flow correspondences are found anew, from the current estimate's image,
            every this many steps; 0: once, at the first step.
        damping: Levenberg-Marquardt damping, relative to the diagonal of ``J^T J`` (> 0).
        max_step: the largest move of one vertex in one step, in shorter sides.
        seed: the subsets' seed.
    """

    steps: int = 5
    max_steps: int = 10
    far: float = 0.005
    associate_every: int = 1
    depth: float = 1.0
    silhouette: float = 1.0
    flow: float = 10.0
    edge: float = 10.0
    bending: float = 20.0
    temporal: float = 0.02
    table: float = 10.0
    depth_scale: float = 0.05
    silhouette_scale: float = 0.1
    flow_scale: float = 0.05
    max_points: int = 800
    max_flow: int = 800
    flow_every: int = 2
    damping: float = 1e-3
    max_step: float = 0.1
    seed: int = 0

    def _check(self) -> None:
        check_int("steps", self.steps, minimum=1)
        check_int("max_steps", self.max_steps, minimum=1)
        check_positive("far", self.far)
        check_int("associate_every", self.associate_every, minimum=1)
        for name in ("depth", "silhouette", "flow", "edge", "bending", "temporal", "table"):
            check_positive(name, getattr(self, name), allow_zero=True)
        for name in ("depth_scale", "silhouette_scale", "flow_scale", "damping", "max_step"):
            check_positive(name, getattr(self, name))
        check_int("max_points", self.max_points, minimum=1)
        check_int("max_flow", self.max_flow, minimum=1)
        check_int("flow_every", self.flow_every, minimum=0)
        check_int("seed", self.seed, minimum=0)


@dataclass
class GaussNewtonResult:
    """What :func:`gauss_newton` found.

    Attributes:
        vertices: (V, 3) the refined estimate, the input's dtype.
        evaluations: exact ray casts made (one a step that associates anew, and one for a flow
            found at a step that does not).
        costs: one dict a step, each term's weighted cost at the step's start (the sum of its
            squared weighted residuals; a term with nothing to compare is absent).
    """

    vertices: torch.Tensor
    evaluations: int
    costs: list


_MAX_NEAREST = 20000


def _geman_mcclure_weights(r2: np.ndarray, scale: float) -> np.ndarray:
    """IRLS weights of the Geman-McClure cost ``r2 c^2 / (r2 + c^2)``: its derivative in ``r2``,
    ``c^4 / (r2 + c^2)^2``, 1 at zero."""
    c2 = scale * scale
    return (c2 / (r2 + c2)) ** 2


class _Structure:
    """A template's fixed part of the normal equations: the vertex order that makes them banded
    and the uniform Laplacian's ``L^T L``, computed once per template.

    Every term couples only the vertices of one face, of one edge or of one one-ring (the bending
    term's ``L^T L``: a two-ring), so with the vertices in reverse Cuthill-McKee order of the
    two-ring graph the 3V x 3V matrix (vertex-major, x y z per vertex) is banded.

    Attributes:
        rank: (V,) each vertex's place in the order.
        width: the band's half-width over vertices (its largest ``|rank[a] - rank[b]|`` of a coupled pair).
        lap: (V, V) sparse uniform Laplacian; ``lap_band``: ``L^T L`` in the order, as LAPACK's lower
            band (width + 1, V).
    """

    def __init__(self, template: Template):
        import scipy.sparse as sp
        from scipy.sparse.csgraph import reverse_cuthill_mckee

        from sft.geometry import uniform_laplacian

        v = template.num_verts
        lap = uniform_laplacian(v, template.edges.cpu(), dtype=torch.float64)
        self.lap = sp.csr_matrix((lap.values().numpy(), lap.indices().numpy()), shape=(v, v))
        ltl = (self.lap.T @ self.lap).tocoo()
        ring = abs(self.lap) + sp.eye(v)  # each vertex's one-ring (positive: the product below cancels nothing)
        pattern = (ring.T @ ring).tocsr()  # the two-ring
        order = reverse_cuthill_mckee(pattern, symmetric_mode=True)
        self.rank = np.empty(v, np.int64)
        self.rank[order] = np.arange(v)
        pairs = pattern.tocoo()
        self.width = int(np.abs(self.rank[pairs.row] - self.rank[pairs.col]).max())
        ra, rb = self.rank[ltl.row], self.rank[ltl.col]
        lower = ra >= rb
        self.lap_band = np.zeros((self.width + 1, v))
        np.add.at(self.lap_band, (ra[lower] - rb[lower], rb[lower]), ltl.data[lower])


_STRUCTURES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _accumulate(offset: np.ndarray, column: np.ndarray, values: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """A band array of ``shape`` holding the sums of ``values`` at (``offset``, ``column``) (same shapes)."""
    flat = np.bincount((offset * shape[1] + column).ravel(), values.ravel(), shape[0] * shape[1])
    return flat.reshape(shape)


def _structure(template: Template) -> _Structure:
    found = _STRUCTURES.get(template)
    if found is None:
        found = _STRUCTURES[template] = _Structure(template)
    return found


class _System:
    """The normal equations ``H dx = -g`` of one Gauss-Newton step, accumulated term by term in
    banded form over the coordinates in :class:`_Structure`'s order (coordinate ``3 rank[v] + d``).

    A term's residuals are given by ``corners`` (N, C) vertex ids with ``coefs`` (N, C) (the
    surface point ``p_n = sum_c coefs[n, c] v[corners[n, c]]``) and either unit directions (each
    coordinate of ``p_n`` minus a target: :meth:`add_points`) or ``dirs`` (N, K, 3) (the residual
    ``dirs[n, k] . p_n`` up to a constant: :meth:`add_rows`); ``weights`` (N,) scale each
    residual, and the term's weight ``w`` comes in as ``w / N`` (the mean of its squares).
    """

    def __init__(self, structure: _Structure):
        self.structure = structure
        v = len(structure.rank)
        self.size = 3 * v
        self.band = np.zeros((3 * structure.width + 3, self.size))  # ordered pairs of coordinates, halved at the end
        self.vertex_band = np.zeros((structure.width + 1, v))  # pairs of vertices, the same for x, y and z
        self.grad = np.zeros(self.size)
        self.costs: dict[str, float] = {}

    def _coords(self, corners: np.ndarray) -> np.ndarray:
        """(N, C, 3) coordinate indices of the corners."""
        return 3 * self.structure.rank[corners][..., None] + np.arange(3)

    def add_points(self, name: str, corners: np.ndarray, coefs: np.ndarray, diff: np.ndarray, weights: np.ndarray,
                   term_weight: float, unit: float) -> None:
        """Residuals ``weights[n] diff[n, d]`` (N, 3), where ``diff = (p_n - target_n) / unit``."""
        n = len(corners)
        if n == 0 or term_weight <= 0:
            return
        w2 = term_weight / n * weights**2  # (N,)
        self.costs[name] = float((w2[:, None] * diff * diff).sum())
        rank = self.structure.rank[corners]  # (N, C)
        a, b = rank[:, :, None], rank[:, None, :]
        hi, lo = np.maximum(a, b), np.minimum(a, b)
        values = (w2[:, None, None] * coefs[:, :, None] * coefs[:, None, :]) / unit**2
        # ordered pairs: an off-diagonal pair comes twice, halved with the rest at the end
        self.vertex_band += _accumulate(hi - lo, lo, values, self.vertex_band.shape)
        grad = (w2[:, None, None] * coefs[:, :, None] * diff[:, None, :]) / unit  # (N, C, 3)
        self.grad += np.bincount(self._coords(corners).ravel(), grad.ravel(), self.size)

    def add_rows(self, name: str, corners: np.ndarray, coefs: np.ndarray, dirs: np.ndarray, residuals: np.ndarray,
                 weights: np.ndarray, term_weight: float) -> None:
        """Residuals ``weights[n] residuals[n, k]`` (N, K), of gradient ``weights[n] coefs[n, c] dirs[n, k]``
        in the coordinates of corner c."""
        n = len(corners)
        if n == 0 or term_weight <= 0:
            return
        scale = np.sqrt(term_weight / n) * weights
        r = scale[:, None] * residuals  # (N, K)
        self.costs[name] = float((r * r).sum())
        k = dirs.shape[1]
        rows = (scale[:, None, None, None] * coefs[:, None, :, None] * dirs[:, :, None, :]).reshape(n, k, -1)  # (N, K, 3C)
        coords = np.broadcast_to(self._coords(corners).reshape(n, 1, -1), rows.shape)
        outer = np.einsum("nki,nkj->nij", rows, rows)  # (N, 3C, 3C)
        a, b = coords[:, 0, :, None], coords[:, 0, None, :]
        hi, lo = np.maximum(a, b), np.minimum(a, b)
        self.band += _accumulate(hi - lo, lo, outer, self.band.shape)
        self.grad += np.bincount(coords.ravel(), (rows * r[:, :, None]).ravel(), self.size)

    def add_laplacian(self, name: str, lap: np.ndarray, term_weight: float, unit: float) -> None:
        """Residuals ``(L v - L v_prior) / unit`` (V, 3), given as ``lap`` (V, 3) at the current estimate."""
        v = len(lap)
        if term_weight <= 0:
            return
        w = term_weight / v / unit**2
        self.costs[name] = float(term_weight / v * ((lap / unit) ** 2).sum())
        # twice: the ordered-pairs convention of vertex_band (its off-diagonal entries are halved)
        band = 2.0 * w * self.structure.lap_band
        band[0] *= 0.5
        self.vertex_band[: len(band)] += band
        grad = w * (self.structure.lap.T @ lap)  # (V, 3)
        self.grad += np.bincount(self._coords(np.arange(v)).ravel(), grad.ravel(), self.size)

    def matrix_band(self) -> np.ndarray:
        """H as LAPACK's lower band ((3 width + 3), 3V)."""
        band = self.band.copy()
        band[1:] *= 0.5
        vertex = self.vertex_band.copy()
        vertex[1:] *= 0.5
        for offset in range(len(vertex)):  # vertex pair offset k: coordinate offset 3k, the same d
            band[3 * offset].reshape(-1, 3)[: len(vertex[offset])] += vertex[offset][:, None]
        return band

    def solve(self, damping: float) -> np.ndarray:
        """The damped Gauss-Newton step (V, 3) in the vertices' own order."""
        import scipy.linalg as la

        band = self.matrix_band()
        diag = band[0]
        floor = 1e-9 * max(float(diag.max()), 1e-12)  # an unconstrained coordinate stays where it is
        band[0] = diag * (1.0 + damping) + floor
        step = -la.solveh_banded(band, self.grad, lower=True, check_finite=False)
        return step.reshape(-1, 3)[self.structure.rank]


def _observed(obs: Observation) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The observation as NumPy arrays: the mask (H, W), the pixels in it with depth (H, W), each
    pixel's back-projected world point (H, W, 3) and its observed normal in the world frame
    (H, W, 3; 0 where unknown)."""
    from sft.render.raycast import camera_rays

    depth = obs.depth[0].detach().cpu().numpy().astype(np.float64)
    mask = obs.mask[0].detach().cpu().numpy()
    c2w = obs.camera.camera_to_world[0].detach().cpu().double().numpy()
    _, rays, _ = camera_rays(obs.camera, 0)  # (H W, 3) K^-1 [x, y, 1] of each pixel, built once per camera
    points = (rays.reshape(depth.shape + (3,)) * depth[..., None]) @ c2w[:3, :3].T + c2w[:3, 3]
    normals = np.einsum("ij,jhw->hwi", c2w[:3, :3], obs.normals.detach().cpu().double().numpy())
    return mask, mask & (depth > 0), points, normals


def gauss_newton(obs: Observation, template: Template, init_vertices: torch.Tensor,
                 settings: GaussNewtonSettings | None = None, *, prior: torch.Tensor | None = None,
                 hits=None) -> GaussNewtonResult:
    """Refine ``init_vertices`` against ``obs`` by a few Gauss-Newton steps (see the module's text).

    Args:
        obs: the observation (its depth, normals, mask and, when it has one, colour image).
        template: the cloth's template.
        init_vertices: (V, 3) the start, near the answer (a tracked frame's prediction).
        settings: :class:`GaussNewtonSettings` (its defaults when None).
        prior: (V, 3) the shape the ``bending`` and ``temporal`` terms keep to (``init_vertices``
            when None).
        hits: :func:`sft.render.raycast.raycast_hits` of ``init_vertices`` in ``obs.camera``, when
            the caller has cast them already (the first step then casts none).

    Returns:
        :class:`GaussNewtonResult`.

    Raises:
        InputError: ``init_vertices`` or ``prior`` not of the template's shape (V, 3).
    """
    from scipy.spatial import cKDTree

    from sft.refine.flow import flow_matches
    from sft.render.raycast import raycast_hits

    s = GaussNewtonSettings() if settings is None else settings
    if not isinstance(s, GaussNewtonSettings):
        raise InputError(f"settings must be a GaussNewtonSettings, got {type(s).__name__}")
    v0 = torch.as_tensor(init_vertices)
    shape = tuple(template.verts.shape)
    if tuple(v0.shape) != shape:
        raise InputError(f"init_vertices must have the template's shape {shape}, got {tuple(v0.shape)}")
    if prior is not None and tuple(prior.shape) != shape:
        raise InputError(f"prior must have the template's shape {shape}, got {tuple(prior.shape)}")
    if hits is not None and hits.face_ids.shape != (obs.camera.height, obs.camera.width):
        raise ValueError(f"hits are of a {hits.face_ids.shape} image, the camera's is "
                         f"{(obs.camera.height, obs.camera.width)}")
    verts = v0.detach().cpu().double().numpy().copy()
    anchor = verts.copy() if prior is None else torch.as_tensor(prior).detach().cpu().double().numpy()
    side = float(template.shorter_side)
    faces = template.faces.cpu().numpy()
    nv = len(verts)
    rng = np.random.default_rng(s.seed)

    def subset(n: int, count: int) -> np.ndarray:
        return np.sort(rng.choice(n, count, replace=False)) if n > count else np.arange(n)

    mask, valid, points_img, normals_img = _observed(obs)
    has_normal = np.linalg.norm(normals_img, axis=-1) > 0.5
    obs_ys, obs_xs = np.nonzero(valid)
    obs_points = points_img[obs_ys, obs_xs]
    # the nearest observed point to a drawn one, among at most _MAX_NEAREST of them (a camera's
    # full-resolution frame holds far more than a step needs)
    near = obs_points[subset(len(obs_points), _MAX_NEAREST)]
    tree = cKDTree(near) if len(near) else None

    edges = template.edges.cpu().numpy()
    rest = template.rest_edge_lengths.cpu().double().numpy()
    structure = _structure(template)
    lap_anchor = structure.lap @ anchor

    evaluations = 0
    flow = None
    use_flow = s.flow > 0 and obs.has_rgb
    costs = []
    most = max(s.steps, s.max_steps)
    for step_index in range(most):
        system = _System(structure)
        associate = step_index % s.associate_every == 0
        if associate:  # which surface point each pixel sees, anew
            if step_index == 0 and hits is not None:
                drawn = hits
            else:
                drawn = raycast_hits(verts, faces, obs.camera)
                evaluations += 1
            face_img = drawn.face_ids
            d_ys, d_xs = np.nonzero(face_img >= 0)
            d_corners = faces[face_img[d_ys, d_xs]]
            d_bary = drawn.bary[d_ys, d_xs]
        if use_flow and (flow is None or (s.flow_every and step_index % s.flow_every == 0)):
            if associate:
                flow_hits = drawn
            else:
                flow_hits, evaluations = raycast_hits(verts, faces, obs.camera), evaluations + 1
            flow = flow_matches(obs, template, torch.from_numpy(verts).float(), max_matches=s.max_flow, seed=s.seed,
                                hits=flow_hits)
            flow = flow.subset(flow.has_depth)
        d_points = np.einsum("nc,ncd->nd", d_bary, verts[d_corners])

        # depth: drawn inside the observed mask, point-to-plane along the observed normal
        inside = valid[d_ys, d_xs] & has_normal[d_ys, d_xs]
        pick = np.nonzero(inside)[0]
        pick = pick[subset(len(pick), s.max_points)]
        if len(pick):
            n = normals_img[d_ys[pick], d_xs[pick]]
            q = points_img[d_ys[pick], d_xs[pick]]
            r = np.einsum("nd,nd->n", n, d_points[pick] - q) / side
            w = _geman_mcclure_weights(r * r, s.depth_scale)
            system.add_rows("depth", d_corners[pick], d_bary[pick], n[:, None, :] / side, r[:, None], np.sqrt(w), s.depth)

        if tree is not None and s.silhouette > 0:
            # drawn outside the observed mask: to the nearest observed point
            outside = np.nonzero(~mask[d_ys, d_xs])[0]
            outside = outside[subset(len(outside), s.max_points)]
            # observed where nothing is drawn: the nearest drawn surface point to it
            uncovered = np.nonzero(face_img[obs_ys, obs_xs] < 0)[0]
            uncovered = uncovered[subset(len(uncovered), s.max_points)]
            corners, bary, diff = [], [], []
            if len(outside):
                _, nearest = tree.query(d_points[outside])
                corners.append(d_corners[outside]), bary.append(d_bary[outside])
                diff.append(d_points[outside] - near[nearest])
            if len(uncovered) and len(d_points):
                _, nearest = cKDTree(d_points).query(obs_points[uncovered])
                corners.append(d_corners[nearest]), bary.append(d_bary[nearest])
                diff.append(d_points[nearest] - obs_points[uncovered])
            if corners:
                diff = np.concatenate(diff) / side
                w = _geman_mcclure_weights((diff * diff).sum(1), s.silhouette_scale)
                system.add_points("silhouette", np.concatenate(corners), np.concatenate(bary), diff, np.sqrt(w),
                                  s.silhouette, side)

        if flow is not None and len(flow):
            corners = faces[flow.faces]
            diff = (np.einsum("nc,ncd->nd", flow.bary, verts[corners]) - flow.points) / side
            w = _geman_mcclure_weights((diff * diff).sum(1), s.flow_scale)
            system.add_points("flow", corners, flow.bary, diff, np.sqrt(w), s.flow, side)

        # edge lengths against their rest lengths
        e = verts[edges[:, 1]] - verts[edges[:, 0]]
        length = np.maximum(np.linalg.norm(e, axis=1), 1e-12)
        unit = e / length[:, None]
        system.add_rows("edge", edges[:, ::-1], np.tile([1.0, -1.0], (len(edges), 1)), (unit / rest[:, None])[:, None, :],
                        (length / rest - 1.0)[:, None], np.ones(len(edges)), s.edge)
        # bending: the Laplacian of the displacement from the prior; temporal: the displacement itself
        lap = structure.lap @ verts - lap_anchor
        system.add_laplacian("bending", lap, s.bending, side)
        system.add_points("temporal", np.arange(nv)[:, None], np.ones((nv, 1)), (verts - anchor) / side, np.ones(nv),
                          s.temporal, side)
        below = np.nonzero(verts[:, 2] < 0)[0]
        if len(below):
            system.add_rows("table", below[:, None], np.ones((len(below), 1)),
                            np.broadcast_to([[[0.0, 0.0, 1.0 / side]]], (len(below), 1, 3)), verts[below, 2:3] / side,
                            np.ones(len(below)), s.table)
        costs.append(system.costs)
        step = system.solve(s.damping)
        norm = np.linalg.norm(step, axis=1, keepdims=True)
        limit = s.max_step * side
        step = step * np.minimum(1.0, limit / np.maximum(norm, 1e-12))
        verts = verts + step
        if step_index == 0:  # a start far from its answer moves far at once: it gets more steps
            far = float(np.linalg.norm(step, axis=1).mean()) > s.far * side
        if step_index + 1 >= (most if far else s.steps):
            break
    out = torch.from_numpy(verts).to(dtype=v0.dtype if v0.is_floating_point() else torch.float32, device=v0.device)
    return GaussNewtonResult(out, evaluations, costs)
