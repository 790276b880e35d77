r"""Uniform and cotangent Laplacians, Laplacian smoothing and the report's neighbour-distance term.

Conventions
-----------
For symmetric edge weights :math:`w_{ij}` (0 where :math:`i, j` share no edge) with row sums
:math:`d_i = \sum_j w_{ij}`, two matrices are provided (Sorkine, "Laplacian Mesh Processing",
Eurographics STAR 2005):

* ``normalize=False``: :math:`L = D - W`, i.e. :math:`(Lp)_i = \sum_j w_{ij}(p_i - p_j)`; symmetric,
  positive semi-definite for non-negative weights, the finite-element stiffness matrix for cotangent
  weights;
* ``normalize=True``: :math:`L = I - D^{-1}W`, i.e. :math:`(Lp)_i = p_i - \sum_j w_{ij} p_j / d_i`,
  the vector from the weighted mean of the neighbours to the vertex (the "umbrella" operator of
  Desbrun et al. 1999 for uniform weights). Rows of vertices without neighbours are 0.

Uniform weights are :math:`w_{ij} = 1` for every edge.

Cotangent weights
-----------------
Let :math:`\varphi_i` be the piecewise-linear hat function of vertex :math:`i`. On a triangle
:math:`T = (i, j, k)` with area :math:`A`, :math:`\nabla\varphi_i` is orthogonal to the edge
:math:`e_i` opposite :math:`i`, with length :math:`1/h_i`, :math:`h_i = 2A/|e_i|` the height from
:math:`i`. The gradients of :math:`\varphi_i` and :math:`\varphi_j` make the angle
:math:`\pi - \theta_k`, where :math:`\theta_k` is the corner angle at :math:`k`, and
:math:`A = \tfrac12 |e_i||e_j|\sin\theta_k`, so

.. math:: \int_T \nabla\varphi_i\cdot\nabla\varphi_j
          = A\,\frac{-\cos\theta_k}{h_i h_j}
          = -\frac{\cos\theta_k\,|e_i||e_j|}{4A}
          = -\tfrac12\cot\theta_k .

Summing over the (one or two) triangles that share edge :math:`ij`, with opposite angles
:math:`\alpha_{ij}, \beta_{ij}`, gives the stiffness entry :math:`-w_{ij}`,

.. math:: w_{ij} = \tfrac12\left(\cot\alpha_{ij} + \cot\beta_{ij}\right),

and since :math:`\sum_j \varphi_j \equiv 1` the diagonal is :math:`\sum_j w_{ij}`: the stiffness
matrix is exactly :math:`D - W` (Pinkall & Polthier 1993; Meyer et al. 2003). A boundary edge has a
single term. On a flat mesh the Dirichlet energy of a linear function is reproduced exactly, so
:math:`Lp = 0` at every interior vertex for linear :math:`p` (linear precision); uniform weights lack
this on irregular meshes. Each :math:`\cot\theta = \frac{a\cdot b}{|a \times b|}` is computed from the
two edge vectors :math:`a, b` at the corner, with :math:`|a\times b|` clamped below at
:math:`10^{-6}|a||b|` (:math:`\sin\theta \ge 10^{-6}`) so that degenerate triangles give large but
finite weights; a zero-length edge gives 0.
"""

from __future__ import annotations

import torch

from ._checks import (
    check_choice,
    check_edges,
    check_faces,
    check_num_verts,
    check_points,
    check_tensor,
    check_float,
    safe_divide,
    safe_norm,
)
from .mesh import mesh_edges, vertex_neighbors

__all__ = [
    "uniform_laplacian",
    "cotangent_laplacian",
    "laplacian_smoothing",
    "neighbor_distance",
]

_MIN_SIN = 1e-6  # lower clamp on sin(angle) in the cotangents, see the module docstring


def _cot_weights(verts: torch.Tensor, faces: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Half cotangents per face corner and the edge each one belongs to.

    Returns ``w`` of shape (B, 3F) and the edge end points ``i``, ``j`` of shape (3F,): corner k of
    face f contributes ``0.5 * cot(theta_k)`` to the edge opposite it.
    """
    ws, ii, jj = [], [], []
    for k in range(3):
        c, i, j = faces[:, k], faces[:, (k + 1) % 3], faces[:, (k + 2) % 3]
        a = verts[:, i] - verts[:, c]
        b = verts[:, j] - verts[:, c]
        dot = (a * b).sum(-1)
        sin_ab = safe_norm(torch.linalg.cross(a, b, dim=-1))  # |a||b| sin(theta)
        den = torch.maximum(sin_ab, _MIN_SIN * safe_norm(a) * safe_norm(b))
        ws.append(0.5 * safe_divide(dot, den))
        ii.append(i)
        jj.append(j)
    return torch.cat(ws, dim=1), torch.cat(ii), torch.cat(jj)


def _sparse_laplacian(
    w: torch.Tensor, i: torch.Tensor, j: torch.Tensor, num_verts: int, normalize: bool
) -> torch.Tensor:
    """Assemble L from per-(undirected)-edge weights w (B, E') with end points i, j (E',).

    Duplicate (i, j) pairs are summed, as two faces sharing an edge each bring one cotangent.
    Returns a coalesced sparse COO tensor of shape (B, V, V).
    """
    b = w.shape[0]
    device = w.device
    rows = torch.cat([i, j])
    cols = torch.cat([j, i])
    vals = torch.cat([w, w], dim=1)  # (B, 2E') off-diagonal weights w_ij
    deg = torch.zeros((b, num_verts), dtype=w.dtype, device=device).index_add(1, rows, vals)
    diag = torch.arange(num_verts, device=device)
    if normalize:
        off = -safe_divide(vals, deg[:, rows])
        on = (deg.abs() > torch.finfo(w.dtype).tiny).to(w.dtype)
    else:
        off = -vals
        on = deg
    r = torch.cat([rows, diag])
    c = torch.cat([cols, diag])
    v = torch.cat([off, on], dim=1)  # (B, nnz)
    bidx = torch.arange(b, device=device).repeat_interleave(r.shape[0])
    index = torch.stack([bidx, r.repeat(b), c.repeat(b)])
    return torch.sparse_coo_tensor(index, v.reshape(-1), (b, num_verts, num_verts), check_invariants=False
    ).coalesce()


def uniform_laplacian(
    num_verts: int, edges: torch.Tensor, *, normalize: bool = True, dtype: torch.dtype | None = None
) -> torch.Tensor:
    r"""Uniform (graph) Laplacian as a sparse matrix.

    Parameters
    ----------
    num_verts : int
        V.
    edges : torch.Tensor
        Integer tensor of shape (E, 2), unique undirected edges (e.g. :func:`mesh_edges`);
        a repeated edge counts twice.
    normalize : bool, default True
        True: :math:`L = I - D^{-1}A` (:math:`(Lp)_i = p_i - ` mean of the neighbours);
        False: the combinatorial graph Laplacian :math:`L = D - A`. See the module docstring.
    dtype : torch.dtype, optional
        Dtype of the values; default ``torch.get_default_dtype()``.

    Returns
    -------
    torch.Tensor
        Coalesced sparse COO tensor of shape (V, V) on the device of ``edges``.
    """
    num_verts = check_num_verts(num_verts)
    edges = check_edges(edges, num_verts)
    dtype = torch.get_default_dtype() if dtype is None else dtype
    if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
        raise TypeError(f"dtype must be a floating point torch.dtype, got {dtype}")
    w = torch.ones((1, edges.shape[0]), dtype=dtype, device=edges.device)
    return _sparse_laplacian(w, edges[:, 0], edges[:, 1], num_verts, normalize)[0].coalesce()


def cotangent_laplacian(verts: torch.Tensor, faces: torch.Tensor, *, normalize: bool = False) -> torch.Tensor:
    r"""Cotangent Laplacian with :math:`w_{ij} = \tfrac12(\cot\alpha_{ij} + \cot\beta_{ij})`.

    The weights are derived in the module docstring. The values are differentiable with respect
    to ``verts``.

    Parameters
    ----------
    verts : torch.Tensor
        Float tensor of shape (V, 3) or (B, V, 3).
    faces : torch.Tensor
        Integer tensor of shape (F, 3).
    normalize : bool, default False
        False: :math:`L = D - W` (symmetric stiffness matrix, off-diagonal entries :math:`-w_{ij}`);
        True: :math:`L = I - D^{-1}W`.

    Returns
    -------
    torch.Tensor
        Coalesced sparse COO tensor of shape (V, V), or (B, V, V) for batched ``verts``; dtype and
        device of ``verts``.
    """
    verts = check_tensor(verts, "verts")
    if not ((verts.ndim == 2 or verts.ndim == 3) and verts.shape[-1] == 3):
        raise ValueError(f"verts must have shape (V, 3) or (B, V, 3), got {tuple(verts.shape)}")
    check_float(verts, "verts")
    batched = verts.ndim == 3
    vb = verts if batched else verts.unsqueeze(0)
    faces = check_faces(faces, vb.shape[1]).to(vb.device)
    w, i, j = _cot_weights(vb, faces)
    lap = _sparse_laplacian(w, i, j, vb.shape[1], normalize)
    return lap if batched else lap[0].coalesce()


def _smoothing_vectors(verts: torch.Tensor, faces: torch.Tensor, method: str, detach_weights: bool,
                       edges: torch.Tensor | None = None):
    """(L p) for L = I - D^{-1} W, and whether each vertex has neighbours (weight sum != 0)."""
    if method == "uniform":
        edges = mesh_edges(faces) if edges is None else edges
        i, j = edges[:, 0], edges[:, 1]
        w = verts.new_ones((verts.shape[0], edges.shape[0]))
    else:
        w, i, j = _cot_weights(verts, faces)
        if detach_weights:
            w = w.detach()
    rows = torch.cat([i, j])
    cols = torch.cat([j, i])
    ww = torch.cat([w, w], dim=1)  # (B, 2E)
    wp = torch.zeros_like(verts).index_add(1, rows, ww.unsqueeze(-1) * verts[:, cols])
    deg = torch.zeros(verts.shape[:2], dtype=verts.dtype, device=verts.device).index_add(1, rows, ww)
    has = deg.abs() > torch.finfo(verts.dtype).tiny
    lp = torch.where(has.unsqueeze(-1), verts - safe_divide(wp, deg.unsqueeze(-1)), torch.zeros_like(verts))
    return lp, has


def laplacian_smoothing(
    verts: torch.Tensor, faces: torch.Tensor, *, method: str = "uniform", detach_weights: bool = False,
    edges: torch.Tensor | None = None,
) -> torch.Tensor:
    r"""Laplacian smoothing loss: the mean norm of :math:`(Lp)_i` per mesh.

    .. math:: \mathcal L_{smooth} = \frac1{|V'|} \sum_{i \in V'} \|(Lp)_i\|, \qquad
              (Lp)_i = p_i - \frac{\sum_j w_{ij} p_j}{\sum_j w_{ij}},

    with :math:`L = I - D^{-1}W` (``normalize=True`` in the module's conventions) and :math:`V'` the
    vertices that have neighbours. Normalising by the weight sums keeps both methods in units of
    length and on the same scale (PyTorch3D's ``mesh_laplacian_smoothing`` 'uniform'/'cot' normalise
    the same way, and take the cot weights without gradient, i.e. ``detach_weights=True``). For the report's eq. 10, see :func:`neighbor_distance`.

    Parameters
    ----------
    verts : torch.Tensor
        Float tensor of shape (B, V, 3).
    faces : torch.Tensor
        Integer tensor of shape (F, 3).
    method : {'uniform', 'cot'}, default 'uniform'
        Edge weights: 1 per edge, or the cotangent weights of the current ``verts``.
    detach_weights : bool, default False
        For ``method='cot'``: treat the weights as constants in the backward pass (only
        :math:`p` in :math:`Lp` gets a gradient), which is steadier when triangles become obtuse or
        degenerate during optimisation.
    edges : torch.Tensor, optional
        For ``method='uniform'``: the mesh's unique edges (E, 2) as :func:`mesh_edges` gives them,
        when the caller holds them already (an optimisation loop: finding them takes a sort of all
        face edges).

    Returns
    -------
    torch.Tensor
        Tensor of shape (B,), dtype and device of ``verts``. Zero norms give a zero gradient.
    """
    verts = check_points(verts, "verts")
    faces = check_faces(faces, verts.shape[1]).to(verts.device)
    method = check_choice(method, "method", ("uniform", "cot"))
    if edges is not None:
        edges = check_edges(edges, verts.shape[1]).to(verts.device)
    lp, has = _smoothing_vectors(verts, faces, method, detach_weights, edges)
    n = safe_norm(lp)  # (B, V)
    hf = has.to(verts.dtype)
    return safe_divide((n * hf).sum(dim=1), hf.sum(dim=1))


def neighbor_distance(verts: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    r"""Mean one-ring edge length, the report's smoothing term (eq. 10), taken literally.

    .. math:: \mathcal L = \frac1{N_v}\sum_i \frac1{N_k(i)} \sum_{j \in \mathcal N(i)} \|p_j - p_i\|,

    where :math:`\mathcal N(i)` are the :math:`N_k(i)` vertices sharing an edge with :math:`i` and the
    outer mean runs over the :math:`N_v` vertices that have at least one neighbour. (This penalises
    edge length, i.e. it shrinks the mesh; unlike :func:`laplacian_smoothing` it is not zero on a flat
    regular grid.)

    Parameters
    ----------
    verts : torch.Tensor
        Float tensor of shape (B, V, 3).
    faces : torch.Tensor
        Integer tensor of shape (F, 3).

    Returns
    -------
    torch.Tensor
        Tensor of shape (B,), dtype and device of ``verts``.
    """
    verts = check_points(verts, "verts")
    faces = check_faces(faces, verts.shape[1]).to(verts.device)
    idx, mask = vertex_neighbors(faces, verts.shape[1])
    d = safe_norm(verts[:, idx] - verts.unsqueeze(2))  # (B, V, K); padded slots are zero-length
    m = mask.to(verts.dtype)
    cnt = m.sum(dim=1)  # (V,)
    per_vertex = safe_divide((d * m).sum(dim=-1), cnt)  # (B, V)
    has = (cnt > 0).to(verts.dtype)
    return safe_divide((per_vertex * has).sum(dim=1), has.sum().expand(verts.shape[0]))
