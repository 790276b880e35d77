r"""Discrete Riemannian metric (first fundamental form) of a mesh over its UV parameterisation.

Derivation
----------
On face :math:`f = [p_0, p_1, p_2]` with texture coordinates :math:`[u_0, u_1, u_2]` the
piecewise-linear map :math:`\varphi : \mathbb R^2 \supset \mathrm{UV} \to \mathbb R^3` is affine,
:math:`\varphi(u) = p_0 + J_f (u - u_0)`, with a constant Jacobian :math:`J_f \in \mathbb R^{3\times2}`
fixed by the two edge vectors,

.. math:: \underbrace{[\,p_1 - p_0,\; p_2 - p_0\,]}_{E_f \in \mathbb R^{3\times 2}}
          = J_f \underbrace{[\,u_1 - u_0,\; u_2 - u_0\,]}_{U_f \in \mathbb R^{2\times 2}}
          \quad\Longrightarrow\quad J_f = E_f U_f^{-1}.

A UV displacement :math:`du` moves the surface point by :math:`J_f\,du`, so its squared length is
:math:`ds^2 = du^\top G_f\,du` with the metric tensor (first fundamental form)

.. math:: G_f = J_f^\top J_f = U_f^{-\top} \left(E_f^\top E_f\right) U_f^{-1}.

:math:`E_f^\top E_f` is the 2 x 2 Gram matrix of the edge vectors
(:math:`\|e_1\|^2,\ e_1\cdot e_2,\ \|e_2\|^2`), so :math:`G_f` depends only on edge lengths and the
angle between them: it is invariant to rigid motions and to any bending that keeps every triangle
congruent (an isometry of the piecewise-linear surface), and it changes under stretch or shear. This
is the "2 x 2 discrete Riemannian metric" of the report's isometry regulariser (eq. 6); with the
template's own positions, :math:`G_f^{template}` is the reference an isometric deformation keeps.

Example: a flat grid with spacing :math:`s` in 3D over a UV grid with spacing :math:`\Delta u` in both
directions has :math:`J_f = (s/\Delta u)[I_2; 0]` and :math:`G_f = (s/\Delta u)^2 I_2` on every face.
"""

from __future__ import annotations

import torch

from ._checks import check_faces, check_float, check_points, check_tensor

__all__ = ["metric_tensor"]


def metric_tensor(verts: torch.Tensor, faces: torch.Tensor, uvs: torch.Tensor) -> torch.Tensor:
    r"""Per-face metric tensor :math:`G_f = J_f^\top J_f` of the map UV -> 3D.

    See the module docstring for the derivation.

    Parameters
    ----------
    verts : torch.Tensor
        Float tensor of shape (B, V, 3), surface positions.
    faces : torch.Tensor
        Integer tensor of shape (F, 3).
    uvs : torch.Tensor
        Float tensor of shape (V, 2) (one UV map for the batch) or (B, V, 2); cast to the dtype of
        ``verts``.

    Returns
    -------
    torch.Tensor
        Symmetric positive semi-definite tensor of shape (B, F, 2, 2), dtype and device of ``verts``.

    Raises
    ------
    ValueError
        If a UV triangle is degenerate (zero or near-zero UV area, so :math:`U_f` has no inverse): the
        relative test is :math:`|\det U_f| \le \sqrt{\epsilon}\,\|u_1 - u_0\|\,\|u_2 - u_0\|`, i.e.
        the UV triangle's smallest angle at :math:`u_0` is below about :math:`\sqrt{\epsilon}` radians.
        This check reads the UVs on the host (one synchronisation on GPU).
    """
    verts = check_points(verts, "verts")
    b, v, _ = verts.shape
    faces = check_faces(faces, v).to(verts.device)
    uvs = check_tensor(uvs, "uvs")
    if not (
        (uvs.ndim == 2 and uvs.shape == (v, 2)) or (uvs.ndim == 3 and uvs.shape in ((b, v, 2), (1, v, 2)))
    ):
        raise ValueError(
            f"uvs must have shape (V, 2) or (B, V, 2) with V={v}, B={b} as in verts, got {tuple(uvs.shape)}"
        )
    check_float(uvs, "uvs")
    uvs = uvs.to(device=verts.device, dtype=verts.dtype)
    if uvs.ndim == 2:
        uvs = uvs.unsqueeze(0)

    # UV edge matrix U = [u1 - u0, u2 - u0] (columns), shape (B', F, 2, 2)
    du1 = uvs[:, faces[:, 1]] - uvs[:, faces[:, 0]]
    du2 = uvs[:, faces[:, 2]] - uvs[:, faces[:, 0]]
    det = du1[..., 0] * du2[..., 1] - du2[..., 0] * du1[..., 1]
    scale = torch.linalg.vector_norm(du1, dim=-1) * torch.linalg.vector_norm(du2, dim=-1)
    bad = det.abs() <= torch.finfo(verts.dtype).eps ** 0.5 * scale
    if bool(bad.any()):
        first = int(bad.nonzero()[0, -1])
        raise ValueError(
            f"uvs give {int(bad.sum())} degenerate (zero-area) UV triangle(s), e.g. face {first} with "
            f"UV area {0.5 * float(det.reshape(-1, det.shape[-1])[:, first].abs().min()):.3g}; "
            "metric_tensor needs a non-degenerate UV map"
        )
    # U^{-1} = adj(U) / det(U) for a 2 x 2 matrix; rows of adj are (U11, -U01), (-U10, U00)
    u_inv = torch.stack(
        [
            torch.stack([du2[..., 1], -du2[..., 0]], dim=-1),
            torch.stack([-du1[..., 1], du1[..., 0]], dim=-1),
        ],
        dim=-2,
    ) / det[..., None, None]

    e1 = verts[:, faces[:, 1]] - verts[:, faces[:, 0]]
    e2 = verts[:, faces[:, 2]] - verts[:, faces[:, 0]]
    g11 = (e1 * e1).sum(-1)
    g12 = (e1 * e2).sum(-1)
    g22 = (e2 * e2).sum(-1)
    gram = torch.stack([torch.stack([g11, g12], -1), torch.stack([g12, g22], -1)], -2)  # E^T E
    g = u_inv.transpose(-1, -2) @ gram @ u_inv
    # symmetric in exact arithmetic; remove the rounding asymmetry so downstream losses see G = G^T
    return 0.5 * (g + g.transpose(-1, -2))
