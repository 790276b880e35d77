"""Sanity checks of a simulated cloth: edge stretch, self-intersections, layering.

These are the measures the simulator is tuned and tested against; a dataset generator can use them
to drop the rare bad sample.
"""

from __future__ import annotations

import numpy as np

__all__ = ["edge_stretch", "self_intersections", "flipped_fraction"]


def _check_verts(verts, num_verts: int | None = None) -> np.ndarray:
    v = np.asarray(verts, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"verts must have shape (V, 3), got {v.shape}")
    if num_verts is not None and v.shape[0] != num_verts:
        raise ValueError(f"verts must have shape ({num_verts}, 3) to match the template, got {v.shape}")
    return v


def _check_faces(faces, num_verts: int) -> np.ndarray:
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"faces must be an integer array of shape (F, 3), got {f.shape} {f.dtype}")
    if f.size and (f.min() < 0 or f.max() >= num_verts):
        raise ValueError(f"faces index vertices outside [0, {num_verts})")
    return f.astype(np.int64)


def edge_stretch(verts, template) -> float:
    """Largest relative elongation of a template edge: ``max(|e| / |e_rest|) - 1``.

    Parameters
    ----------
    verts : array_like
        (V, 3) deformed positions.
    template : sft.Template
        Gives the edges (E, 2) and their rest lengths.
    """
    v = _check_verts(verts, template.num_verts)
    edges = template.edges.numpy()
    rest = template.rest_edge_lengths.double().numpy()
    length = np.linalg.norm(v[edges[:, 0]] - v[edges[:, 1]], axis=1)
    return float(np.max(length / rest) - 1.0)


def self_intersections(verts, faces) -> np.ndarray:
    """Pairs of triangles that cross each other (triangles sharing a vertex are not tested).

    Parameters
    ----------
    verts : array_like
        (V, 3) positions.
    faces : array_like
        (F, 3) integer triangles.

    Returns
    -------
    np.ndarray
        (K, 2) int64 face index pairs; empty for a cloth that does not pass through itself.
    """
    v = _check_verts(verts)
    f = _check_faces(faces, v.shape[0])
    from sft._open3d import o3d

    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(f.astype(np.int32)))
    pairs = np.asarray(mesh.get_self_intersecting_triangles(), dtype=np.int64)
    return pairs.reshape(-1, 2)


def flipped_fraction(verts, faces, *, cos: float = 0.2) -> float:
    """Fraction of triangles turned upside down (unit normal z below ``-cos``): flaps folded over.

    The faces must be counter-clockwise seen from +z at rest (as ``Template.grid`` makes them).
    """
    v = _check_verts(verts)
    f = _check_faces(faces, v.shape[0])
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    norm = np.linalg.norm(n, axis=1)
    return float(np.mean(n[:, 2] < -cos * norm))
