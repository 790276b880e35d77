r"""Face normals, face areas and area-weighted vertex normals.

For a face :math:`[p_0, p_1, p_2]` the (unnormalised) normal follows the report's eq. 2,

.. math:: \mathbf n = (p_1 - p_0) \times (p_2 - p_0),

so it points to the side from which the corners turn counter-clockwise, and
:math:`\|\mathbf n\| = 2 A` is twice the face area. Degenerate faces (:math:`\mathbf n = 0`) give a
zero normal and a zero gradient rather than NaN, so a collapsed triangle during optimisation does
not poison the whole backward pass.
"""

from __future__ import annotations

import torch

from ._checks import check_faces, check_points, safe_norm, safe_normalize

__all__ = ["face_normals", "face_areas", "vertex_normals"]


def _cross(verts: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    p0, p1, p2 = verts[:, faces[:, 0]], verts[:, faces[:, 1]], verts[:, faces[:, 2]]
    return torch.linalg.cross(p1 - p0, p2 - p0, dim=-1)


def face_normals(verts: torch.Tensor, faces: torch.Tensor, *, normalize: bool = True) -> torch.Tensor:
    r"""Per-face normals :math:`(p_1 - p_0) \times (p_2 - p_0)`.

    Parameters
    ----------
    verts : torch.Tensor
        Float tensor of shape (B, V, 3).
    faces : torch.Tensor
        Integer tensor of shape (F, 3).
    normalize : bool, default True
        Return unit normals; otherwise the raw cross product, whose length is twice the face area.

    Returns
    -------
    torch.Tensor
        Tensor of shape (B, F, 3), dtype and device of ``verts``. A degenerate face gives a zero
        vector (and zero gradient) when ``normalize`` is True.
    """
    verts = check_points(verts, "verts")
    faces = check_faces(faces, verts.shape[1]).to(verts.device)
    n = _cross(verts, faces)
    return safe_normalize(n) if normalize else n


def face_areas(verts: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    r"""Triangle areas :math:`A = \tfrac12 \|(p_1 - p_0) \times (p_2 - p_0)\|`.

    Parameters
    ----------
    verts : torch.Tensor
        Float tensor of shape (B, V, 3).
    faces : torch.Tensor
        Integer tensor of shape (F, 3).

    Returns
    -------
    torch.Tensor
        Tensor of shape (B, F); 0 with a zero gradient for degenerate faces.
    """
    verts = check_points(verts, "verts")
    faces = check_faces(faces, verts.shape[1]).to(verts.device)
    return 0.5 * safe_norm(_cross(verts, faces))


def vertex_normals(verts: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    r"""Area-weighted unit vertex normals.

    .. math:: \mathbf n_i = \frac{\sum_{f \ni i} A_f \hat{\mathbf n}_f}
                                  {\left\| \sum_{f \ni i} A_f \hat{\mathbf n}_f \right\|},

    computed as the sum of the raw cross products of the incident faces (each is
    :math:`2 A_f \hat{\mathbf n}_f`, and the factor 2 cancels in the normalisation).

    Parameters
    ----------
    verts : torch.Tensor
        Float tensor of shape (B, V, 3).
    faces : torch.Tensor
        Integer tensor of shape (F, 3).

    Returns
    -------
    torch.Tensor
        Tensor of shape (B, V, 3). Vertices in no face, or whose incident face normals cancel, get a
        zero vector and a zero gradient instead of NaN.
    """
    verts = check_points(verts, "verts")
    faces = check_faces(faces, verts.shape[1]).to(verts.device)
    n = _cross(verts, faces)
    acc = torch.zeros_like(verts)
    for k in range(3):
        acc = acc.index_add(1, faces[:, k], n)
    return safe_normalize(acc)
