r"""Rayleigh-quotient (RQ) curvature of GarNet++ (report eqs. 3-5).

Definition
----------
For vertex :math:`i` let :math:`\mathcal N_i` be its closed one-ring: the vertex itself and the
vertices that share an edge with it, :math:`N_K = |\mathcal N_i|`. The local covariance (eq. 4),
centred at the neighbourhood mean :math:`\hat p_i = \frac1{N_K}\sum_{k\in\mathcal N_i} p_k`, is

.. math:: \Sigma_i = \frac1{N_K} \sum_{k \in \mathcal N_i} (p_k - \hat p_i)(p_k - \hat p_i)^\top .

Its eigenvector of smallest eigenvalue is the best-fit plane normal and that eigenvalue measures how
far the neighbourhood leaves the plane: the classical covariance ("surface variation") curvature
measure. Instead of an eigendecomposition (whose gradient is unstable when eigenvalues meet, e.g. on
a flat patch), GarNet++ (Gundogdu et al., "GarNet++: Improving Fast and Accurate Static 3D Cloth
Draping by Curvature Loss", TPAMI 44(1), 2020) evaluates the Rayleigh quotient

.. math:: RQ(\Sigma_i, x) = \frac{x^\top \Sigma_i x}{x^\top x}

at candidate directions and keeps statistics over the neighbourhood (eq. 5):

.. math:: RQ_{min}(i) = \min_{j \in \mathcal N_i} RQ(\Sigma_i, n_j), \qquad
          RQ_{max}(i) = \max_{j \in \mathcal N_i} RQ(\Sigma_i, n_j),

where :math:`n_j` are the (area-weighted, unit) **vertex normals** of the neighbourhood. Because
:math:`\lambda_{min}(\Sigma_i) \le RQ(\Sigma_i, x) \le \lambda_{max}(\Sigma_i)` for every :math:`x`,
both values are upper bounds of :math:`\lambda_{min}(\Sigma_i)`, the out-of-plane variance of the
neighbourhood, and approach it where the normals :math:`n_j` approach the best-fit-plane normal (the
smallest-eigenvalue eigenvector), as they do on a finely sampled smooth surface. The spread
:math:`RQ_{max} - RQ_{min}` grows where the normals turn within the ring.

Why the normals and not the positions
-------------------------------------
The report writes the quotient at ":math:`p_j`". Taken literally, :math:`RQ(\Sigma_i, p_j)`
depends on where the origin is (it is not translation invariant) and is not zero on a plane (a
position vector generally has components along the in-plane eigenvectors, whose eigenvalues are
about the squared edge length), so it would measure placement and sampling, not bending. GarNet++'s
abstract describes the loss as computing "the local covariance matrices of the 3D points" and
comparing "the Rayleigh quotients of the prediction and PBS", which fixes :math:`\Sigma_i`; the only
choice of :math:`x` with the properties such a curvature needs is a direction tied to the surface,
the vertex normals, and that is the choice made here. With :math:`x = n_j`:

* a plane in any orientation gives exactly 0 (up to rounding): all :math:`n_j` equal the plane
  normal :math:`n`, and :math:`n^\top \Sigma_i n = \frac1{N_K}\sum_k (n\cdot(p_k - \hat p_i))^2 = 0`;
* it is invariant to translations (:math:`\Sigma_i` is centred, normals do not move) and rotations
  (:math:`\Sigma_i \mapsto R\Sigma_i R^\top,\ n_j \mapsto R n_j`);
* it grows with bending: on a cylinder of radius :math:`r` sampled with spacing :math:`h`, the
  normals tilt by about :math:`h/r` within the ring and the ring sags by about :math:`h^2/(2r)`, so
  :math:`RQ \sim h^4/r^2` (a tighter cylinder gives larger values);
* it is differentiable everywhere that :math:`\min`/:math:`\max` are (ties share the gradient).

It scales as length squared (:math:`p \mapsto s p` gives :math:`RQ \mapsto s^2 RQ`), as a covariance
does. The quadratic form is evaluated as :math:`\frac1{N_K}\sum_k (n_j\cdot(p_k-\hat p_i))^2`,
which equals :math:`n_j^\top\Sigma_i n_j` and is non-negative by construction even in rounding.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from ._checks import check_faces, check_points, safe_divide
from .mesh import vertex_neighbors
from .normals import vertex_normals

__all__ = ["RQCurvature", "rq_curvature"]


class RQCurvature(NamedTuple):
    """Per-vertex minimum and maximum Rayleigh quotients, each of shape (B, V)."""

    rq_min: torch.Tensor
    rq_max: torch.Tensor


def rq_curvature(verts: torch.Tensor, faces: torch.Tensor, *, include_center: bool = True) -> RQCurvature:
    r"""Rayleigh-quotient curvature :math:`(RQ_{min}, RQ_{max})` per vertex (report eqs. 3-5).

    See the module docstring for the definition, the reason the quotient is taken at the vertex
    normals :math:`n_j`, and its invariances.

    Parameters
    ----------
    verts : torch.Tensor
        Float tensor of shape (B, V, 3).
    faces : torch.Tensor
        Integer tensor of shape (F, 3).
    include_center : bool, default True
        Whether vertex :math:`i` itself belongs to its neighbourhood :math:`\mathcal N_i` (both in
        :math:`\Sigma_i` and among the normals :math:`n_j`). With False only the one-ring neighbours
        are used, as a literal reading of eq. 4.

    Returns
    -------
    RQCurvature
        Named tuple ``(rq_min, rq_max)`` of tensors of shape (B, V), dtype and device of ``verts``;
        0 for vertices without neighbours.

    Examples
    --------
    >>> verts = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]]])
    >>> faces = torch.tensor([[0, 1, 2], [2, 1, 3]])
    >>> rq_curvature(verts, faces).rq_max  # flat
    tensor([[0., 0., 0., 0.]])
    >>> bent = verts.clone()
    >>> bent[0, 3, 2] = 0.5
    >>> rq_min, rq_max = rq_curvature(bent, faces)
    >>> bool((rq_max > 0).all())
    True

    The report's curvature loss (eq. 5) against ground-truth vertices ``gt``:

    >>> gt_min, gt_max = rq_curvature(verts, faces)
    >>> loss = ((rq_min - gt_min) ** 2 + (rq_max - gt_max) ** 2).mean()
    """
    verts = check_points(verts, "verts")
    b, v, _ = verts.shape
    faces = check_faces(faces, v).to(verts.device)
    idx, mask = vertex_neighbors(faces, v)
    if include_center:
        idx = torch.cat([torch.arange(v, device=verts.device).unsqueeze(1), idx], dim=1)
        mask = torch.cat([torch.ones((v, 1), dtype=torch.bool, device=verts.device), mask], dim=1)
    if idx.shape[1] == 0:
        zero = verts.new_zeros((b, v))
        return RQCurvature(zero, zero.clone())

    m = mask.to(verts.dtype).unsqueeze(-1)  # (V, K, 1)
    count = m.sum(dim=1).clamp_min(1.0)  # (V, 1)
    pts = verts[:, idx]  # (B, V, K, 3)
    mean = (pts * m).sum(dim=2) / count  # (B, V, 3), the neighbour mean \hat p_i
    centred = (pts - mean.unsqueeze(2)) * m  # padded slots contribute nothing
    normals = vertex_normals(verts, faces)[:, idx]  # (B, V, K, 3), n_j

    # proj[b, i, j, k] = n_j . (p_k - \hat p_i);  n_j^T Sigma_i n_j = mean_k proj^2
    proj = torch.einsum("bvjc,bvkc->bvjk", normals, centred)
    quad = (proj * proj).sum(dim=-1) / count
    rq = safe_divide(quad, (normals * normals).sum(dim=-1))  # (B, V, K)

    inf = torch.tensor(float("inf"), dtype=verts.dtype, device=verts.device)
    rq_min = torch.where(mask, rq, inf).amin(dim=-1)
    rq_max = torch.where(mask, rq, -inf).amax(dim=-1)
    has = mask.any(dim=-1)
    zero = torch.zeros((), dtype=verts.dtype, device=verts.device)
    return RQCurvature(torch.where(has, rq_min, zero), torch.where(has, rq_max, zero))
