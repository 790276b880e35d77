"""Mesh connectivity: unique edges, padded one-ring neighbours, edge lengths.

Faces are a single (F, 3) integer tensor shared by every mesh of a batch (the template's topology
never changes in shape-from-template); vertex positions are batched, (B, V, 3).
"""

from __future__ import annotations

import torch

from ._checks import check_edges, check_faces, check_num_verts, check_points, safe_norm

__all__ = ["mesh_edges", "vertex_neighbors", "edge_lengths", "edge_stretch"]


def mesh_edges(faces: torch.Tensor) -> torch.Tensor:
    """Unique undirected edges of a triangle mesh.

    Parameters
    ----------
    faces : torch.Tensor
        Integer tensor of shape (F, 3), vertex indices of each triangle.

    Returns
    -------
    torch.Tensor
        Long tensor of shape (E, 2) with ``edges[:, 0] < edges[:, 1]``, rows sorted
        lexicographically, each undirected edge once (an interior edge shared by two faces
        appears once). On the device of ``faces``.

    Examples
    --------
    >>> mesh_edges(torch.tensor([[0, 1, 2], [2, 1, 3]]))
    tensor([[0, 1],
            [0, 2],
            [1, 2],
            [1, 3],
            [2, 3]])
    """
    faces = check_faces(faces)
    if faces.shape[0] == 0:
        return faces.new_zeros((0, 2))
    e = torch.cat([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]], dim=0)
    e, _ = e.sort(dim=1)
    # unique(dim=0) both removes duplicates and returns the rows in lexicographic order
    return torch.unique(e, dim=0)


def vertex_neighbors(faces: torch.Tensor, num_verts: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Padded one-ring adjacency, for vectorised per-vertex operations.

    Vertex ``i``'s neighbours (the vertices sharing an edge with it) are ``idx[i, mask[i]]``, in
    increasing index order. Rows are padded to K = max valence; padded entries hold ``i`` itself, so
    a gather through ``idx`` is always in range and a padded slot looks like a zero-length edge,
    but they must still be excluded through ``mask``.

    Parameters
    ----------
    faces : torch.Tensor
        Integer tensor of shape (F, 3).
    num_verts : int
        V, the number of vertices (isolated vertices get an all-False mask row).

    Returns
    -------
    idx : torch.Tensor
        Long tensor of shape (V, K).
    mask : torch.Tensor
        Bool tensor of shape (V, K), True where ``idx`` holds a real neighbour.
    """
    num_verts = check_num_verts(num_verts)
    faces = check_faces(faces, num_verts)
    device = faces.device
    edges = mesh_edges(faces)
    src = torch.cat([edges[:, 0], edges[:, 1]])
    dst = torch.cat([edges[:, 1], edges[:, 0]])
    # sort by (src, dst): each vertex's neighbours become one contiguous, ordered run
    order = torch.argsort(src * max(num_verts, 1) + dst)
    src, dst = src[order], dst[order]
    deg = torch.bincount(src, minlength=num_verts)
    k = int(deg.max()) if deg.numel() > 0 else 0
    start = torch.cumsum(deg, 0) - deg
    slot = torch.arange(src.shape[0], device=device) - start[src]
    idx = torch.arange(num_verts, device=device).unsqueeze(1).repeat(1, k)
    mask = torch.zeros((num_verts, k), dtype=torch.bool, device=device)
    idx[src, slot] = dst
    mask[src, slot] = True
    return idx, mask


def edge_lengths(verts: torch.Tensor, edges: torch.Tensor) -> torch.Tensor:
    """Euclidean length of each edge, ``||p_j - p_i||``.

    Parameters
    ----------
    verts : torch.Tensor
        Float tensor of shape (B, V, 3).
    edges : torch.Tensor
        Integer tensor of shape (E, 2), for example from :func:`mesh_edges`.

    Returns
    -------
    torch.Tensor
        Tensor of shape (B, E), dtype and device of ``verts``. A zero-length edge gives 0 with a zero
        (not NaN) gradient.
    """
    verts = check_points(verts, "verts")
    edges = check_edges(edges, verts.shape[1]).to(verts.device)
    return safe_norm(verts[:, edges[:, 1]] - verts[:, edges[:, 0]])


def edge_stretch(verts: torch.Tensor, edges: torch.Tensor, rest_lengths: torch.Tensor) -> tuple[float, float]:
    """``(mean, max)`` of ``|L / L0 - 1|`` over the edges of one mesh, in float64.

    Parameters
    ----------
    verts : torch.Tensor
        Float tensor of shape (V, 3).
    edges : torch.Tensor
        Integer tensor of shape (E, 2).
    rest_lengths : torch.Tensor
        Tensor of shape (E,), the rest lengths ``L0``.
    """
    ratio = edge_lengths(verts[None].double(), edges)[0] / rest_lengths.double() - 1.0
    return float(ratio.abs().mean()), float(ratio.abs().max())
