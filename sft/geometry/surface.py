"""Points on a mesh's surface: uniform samples, and the vertices a rendered view shows."""

from __future__ import annotations

import torch

from .normals import face_areas

__all__ = ["sample_surface", "visible_vertices"]


def visible_vertices(face_ids: torch.Tensor, faces: torch.Tensor, num_verts: int) -> torch.Tensor:
    """(V,) bool: vertices of the faces that appear in ``face_ids`` (any shape, -1 = background)."""
    shown = torch.unique(face_ids[face_ids >= 0])
    visible = torch.zeros(num_verts, dtype=torch.bool)
    if shown.numel():
        visible[faces[shown.cpu()].reshape(-1)] = True
    return visible


def sample_surface(verts: torch.Tensor, faces: torch.Tensor, count: int, *, seed: int = 0) -> torch.Tensor:
    """``count`` points (count, 3) uniformly on the surface (area-weighted faces, uniform barycentrics).

    The faces and barycentrics are drawn from ``seed`` and the *rest* areas are not used, so two
    meshes of one topology sampled with one seed get corresponding points only if their areas match;
    Chamfer needs no correspondence, so that is fine.
    """
    gen = torch.Generator().manual_seed(seed)
    areas = face_areas(verts[None].double(), faces)[0]
    if float(areas.sum()) <= 0:
        return verts[faces[:, 0]][:1].expand(count, 3).clone()
    face = torch.multinomial(areas / areas.sum(), count, replacement=True, generator=gen)
    r1, r2 = torch.rand(count, generator=gen, dtype=torch.float64), torch.rand(count, generator=gen, dtype=torch.float64)
    s = r1.sqrt()  # uniform on the triangle
    w = torch.stack([1 - s, s * (1 - r2), s * r2], dim=-1)
    tri = verts.double()[faces[face]]  # (count, 3, 3)
    return (w[..., None] * tri).sum(1).to(verts.dtype)
