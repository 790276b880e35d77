"""Make templates: a regular grid of a given spacing, or a user's cloth mesh made regular and flat.

:func:`template_from_mesh` turns any single-sheet cloth mesh that pymeshlab reads (OBJ, PLY, STL, OFF,
...; irregular, with or without UVs) into a :class:`~sft.template.Template`:

1. load; remove duplicate and null faces, duplicate and unreferenced vertices; orient the faces
   coherently;
2. refuse what is not one open, manifold sheet: several pieces, a closed surface (no boundary edge),
   edges shared by more than two faces, sheets touching at a vertex;
3. express it in its best-fit frame: the area-weighted principal axes ``e1, e2`` of the surface and
   ``n = e1 x e2``, with ``n`` chosen on the side the faces face (so the mesh's front becomes +z);
4. flatten: a near-planar sheet (largest distance from the plane at most ``5%`` of its extent) is
   projected onto the plane and then remeshed; any other sheet is remeshed on its 3D surface and
   laid flat by least-squares conformal maps (LSCM, Levy et al. 2002, pymeshlab's filter), scaled to
   keep its area. A cloth is (nearly) developable, so LSCM keeps its edge lengths; a surface that would
   have to stretch (a hemisphere) is refused;
5. remesh with isotropic explicit remeshing (Hoppe et al. 1993; Botsch and Kobbelt 2004) at a target
   edge length ``spacing``;
6. rotate the flat layout onto its 2D principal axes, centre its bounding box at the origin on the
   table plane z = 0, faces counter-clockwise seen from +z, and give it planar UVs:
   ``u = (x - x_min) / (x_max - x_min)`` along the first principal axis (the longer one),
   ``v = (y - y_min) / (y_max - y_min)`` along the second, as :meth:`Template.grid` does.

Surface moments (used for the principal axes): for a triangle ``(a, b, c)`` with area ``A`` and
``s = a + b + c``, ``int x dA = A s / 3`` and ``int x x^T dA = A / 12 (a a^T + b b^T + c c^T + s s^T)``.
"""

from __future__ import annotations

import math
import numbers
import os
from pathlib import Path

import cv2
import numpy as np
import torch

from sft.errors import InputError
from sft.template import Template, _check_mesh_file
from sft.texture import TEXTURE_KINDS, make_texture

__all__ = ["MAX_TEMPLATE_VERTS", "grid_template", "load_texture_image", "template_from_mesh"]

MAX_TEMPLATE_VERTS = 100_000
"""The most vertices a template made here may have."""

_PLANAR_TOL = 0.05  # largest distance from the best-fit plane, as a fraction of the extent
_STRETCH_TOL = 0.05  # largest relative edge-length change of 95% of the edges when flattened
_TEXTURE_LONG_SIDE_PX = 768  # the default 4 x 6 grid's texture is 512 x 768


def grid_template(
    width: float,
    height: float,
    spacing: float,
    *,
    texture: str | os.PathLike | np.ndarray = "textured",
    seed: int = 0,
) -> Template:
    """A flat ``width x height`` grid on z = 0 whose vertices are ``spacing`` apart.

    ``nx = round(width / spacing) + 1`` and ``ny = round(height / spacing) + 1``.

    Args:
        width, height: extent along x and y; each must be a multiple of ``spacing``.
        spacing: distance between neighbouring grid vertices (> 0).
        texture: {'textured', 'plain'}, the path of an image, or an (Ht, Wt, 3) uint8 RGB image.
        seed: seed of the procedural texture.

    Raises:
        ValueError: a size that is not a multiple of the spacing, or fewer than 2 or more than
            :data:`MAX_TEMPLATE_VERTS` vertices in all.

    Example:
        >>> t = grid_template(4.0, 6.0, 0.2)
        >>> t.grid_shape
        (31, 21)
    """
    for label, value in (("width", width), ("height", height), ("spacing", spacing)):
        if not (isinstance(value, numbers.Real) and math.isfinite(value) and value > 0):
            raise InputError(f"{label} must be a positive number, got {value!r}")
    counts = []
    for label, value in (("width", width), ("height", height)):
        steps = value / spacing
        if abs(steps - round(steps)) > 1e-6 * max(1.0, steps):
            raise InputError(
                f"{label} {value:g} is not a multiple of the spacing {spacing:g} ({steps:.4g} steps); "
                f"try a spacing of {value / max(1, round(steps)):g}"
            )
        counts.append(round(steps) + 1)
    nx, ny = counts
    if nx < 2 or ny < 2:
        raise InputError(f"the grid needs at least 2 vertices per side, got {nx} x {ny}")
    if nx * ny > MAX_TEMPLATE_VERTS:
        raise InputError(
            f"a {nx} x {ny} grid has {nx * ny} vertices, more than {MAX_TEMPLATE_VERTS}; use a larger spacing"
        )
    image = texture if isinstance(texture, str) and texture in TEXTURE_KINDS else _user_texture(texture)
    return Template.grid(float(width), float(height), nx, ny, texture=image, texture_seed=seed)


def load_texture_image(path: str | os.PathLike) -> np.ndarray:
    """Read an image file as an (Ht, Wt, 3) uint8 RGB array (alpha dropped, grey expanded).

    Raises:
        InputError: the file does not exist or is not an image.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such texture image (expected 'textured', 'plain' or an image file)")
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise InputError(f"{path}: cannot decode the texture image")
    return np.ascontiguousarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))


def template_from_mesh(
    path: str | os.PathLike,
    *,
    spacing: float | None = None,
    texture: str | os.PathLike | np.ndarray = "textured",
    seed: int = 0,
) -> Template:
    """Make a flat, regular template on z = 0 from a user's mesh of a cloth (see the module docstring).

    Args:
        path: any mesh file pymeshlab reads; UVs in it are ignored (new ones are computed).
        spacing: target edge length of the remeshed template; default: 1/20 of the sheet's shorter
            extent in its best-fit plane.
        texture: {'textured', 'plain'}, the path of an image, or an (Ht, Wt, 3) uint8 RGB image; it is
            stretched over the UV square, i.e. over the sheet's bounding box.
        seed: seed of the procedural texture.

    Returns:
        A :class:`Template` with ``grid_shape=None`` named after the file; ``template.rest_edge_lengths``
        gives the edge lengths achieved.

    Raises:
        InputError: the file is missing or unreadable, or the mesh is not one open manifold sheet, or
            it cannot be flattened without stretching, or ``spacing`` would give too many vertices.
    """
    path = Path(path)
    if spacing is not None and not (isinstance(spacing, numbers.Real) and math.isfinite(spacing) and spacing > 0):
        raise InputError(f"spacing must be a positive number, got {spacing!r}")
    ms = _load_clean(path)
    verts = ms.current_mesh().vertex_matrix().astype(np.float64)
    faces = ms.current_mesh().face_matrix().astype(np.int64)

    # Best-fit frame: e1, e2 in the plane, n facing where the faces face.
    centre, axes, spans = _principal_frame(verts, faces)
    if spans[1] <= 1e-9 * max(spans[0], 1e-300):
        raise InputError(f"{path}: the mesh is degenerate (its vertices lie on a line)")
    local = (verts - centre) @ axes.T  # (V, 3): in-plane x, y and height z
    distance = float(np.abs(local[:, 2]).max())
    planar = distance <= _PLANAR_TOL * spans[0]

    if spacing is None:
        spacing = spans[1] / 20.0
    if spacing > spans[1] / 2.0:
        raise InputError(
            f"{path}: spacing {spacing:g} is too coarse for a sheet {spans[0]:.4g} x {spans[1]:.4g}; "
            f"expected at most half the shorter side ({spans[1] / 2:.4g})"
        )
    area = float(ms.get_geometric_measures()["surface_area"])
    expected_verts = 2.0 * area / (math.sqrt(3.0) * spacing**2)  # equilateral triangles, 6 per vertex
    if expected_verts > MAX_TEMPLATE_VERTS:
        raise InputError(
            f"{path}: spacing {spacing:g} would give about {expected_verts:.0f} vertices, more than "
            f"{MAX_TEMPLATE_VERTS}; use a larger spacing"
        )

    if planar:
        local[:, 2] = 0.0
        ms = _remesh(np.ascontiguousarray(local), faces, spacing)
        flat = ms.current_mesh().vertex_matrix()[:, :2].astype(np.float64)
        faces = ms.current_mesh().face_matrix().astype(np.int64)
        folded = int((_signed_areas(flat, faces) <= 0).sum())
        if folded:
            raise InputError(
                f"{path}: the sheet folds over itself seen along its normal ({folded} faces turn back); "
                "expected a single layer that rests flat"
            )
    else:
        ms = _remesh(np.ascontiguousarray(local), faces, spacing)
        flat, faces = _flatten_lscm(ms, path)

    flat = _align_2d(flat, faces)
    lo, hi = flat.min(0), flat.max(0)
    uvs = (flat - lo) / (hi - lo)
    rest = np.concatenate([flat - (lo + hi) / 2.0, np.zeros((len(flat), 1))], axis=1)
    extent = hi - lo
    scale = _TEXTURE_LONG_SIDE_PX / float(extent.max())
    image = _texture_image(texture, max(8, round(extent[0] * scale)), max(8, round(extent[1] * scale)), seed)
    return Template(
        verts=torch.from_numpy(np.ascontiguousarray(rest)).float(),
        faces=torch.from_numpy(np.ascontiguousarray(faces)).long(),
        uvs=torch.from_numpy(np.ascontiguousarray(uvs)).float(),
        texture=torch.from_numpy(np.ascontiguousarray(image)),
        grid_shape=None,
        name=path.stem,
    )


# --------------------------------------------------------------------------- helpers
def _texture_image(texture, width: int, height: int, seed: int) -> np.ndarray:
    if isinstance(texture, str) and texture in TEXTURE_KINDS:
        return make_texture(texture, width=width, height=height, seed=seed)
    return _user_texture(texture)


def _user_texture(texture) -> np.ndarray:
    """An image given as an array or a path (anything but a texture kind)."""
    if isinstance(texture, np.ndarray):
        if texture.ndim != 3 or texture.shape[2] != 3 or texture.dtype != np.uint8:
            raise InputError(f"texture image must be (Ht, Wt, 3) uint8, got {texture.shape} {texture.dtype}")
        return texture
    if isinstance(texture, (str, os.PathLike)):
        return load_texture_image(texture)
    raise TypeError(f"texture must be one of {TEXTURE_KINDS}, an image path or an array, got {type(texture).__name__}")


def _load_clean(path: Path):
    """Load ``path`` into a MeshSet, clean it and check that it is one open manifold sheet."""
    import pymeshlab

    if not path.is_file():
        raise InputError(f"{path}: no such mesh file")
    _check_mesh_file(path, triangles=False)
    ms = pymeshlab.MeshSet()
    try:
        ms.load_new_mesh(str(path))
    except (MemoryError, ValueError) as exc:  # C++ bad_alloc, length_error
        raise InputError(f"{path}: cannot read the mesh ({exc})") from None
    except pymeshlab.PyMeshLabException as exc:
        details = [line.strip() for line in str(exc).splitlines() if line.strip()]
        reason = details[-1].removeprefix("Error details:").strip() if details else "unknown error"
        raise InputError(f"{path}: cannot read the mesh ({reason})") from None
    mesh = ms.current_mesh()
    if mesh.face_number() == 0:
        raise InputError(f"{path}: the file holds no faces (a point cloud?); expected a triangle mesh of the cloth")
    if not np.isfinite(mesh.vertex_matrix()).all():
        raise InputError(f"{path}: the mesh has non-finite vertex coordinates")
    ms.meshing_remove_duplicate_vertices()
    ms.meshing_remove_duplicate_faces()
    ms.meshing_remove_null_faces()
    ms.meshing_remove_unreferenced_vertices()
    if ms.current_mesh().face_number() == 0:
        raise InputError(f"{path}: every face of the mesh has zero area")

    topo = ms.get_topological_measures()
    problems = []
    if topo["connected_components_number"] != 1:
        problems.append(f"{topo['connected_components_number']} separate pieces")
    if topo["non_two_manifold_edges"]:
        problems.append(f"{topo['non_two_manifold_edges']} non-manifold edges (shared by more than two faces)")
    if topo["non_two_manifold_vertices"]:
        problems.append(f"{topo['non_two_manifold_vertices']} non-manifold vertices (sheets touching at a point)")
    if topo["boundary_edges"] == 0:
        problems.append("no boundary edge (a closed surface)")
    if problems:
        raise InputError(f"{path}: the mesh has {', '.join(problems)}; expected one open, single-layer sheet of cloth")
    ms.meshing_re_orient_faces_coherently()
    return ms


def _surface_moments(verts: np.ndarray, faces: np.ndarray):
    """Area, centroid and covariance of the surface (exact for the triangles)."""
    tri = verts[faces]  # (F, 3, D)
    if verts.shape[1] == 3:
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    else:
        area = np.abs(_signed_areas(verts, faces))
    total = float(area.sum())
    s = tri.sum(1)  # (F, D)
    centroid = (area[:, None] * s).sum(0) / (3.0 * total)
    second = np.einsum("f,fkd,fke->de", area, tri, tri) + np.einsum("f,fd,fe->de", area, s, s)
    cov = second / (12.0 * total) - np.outer(centroid, centroid)
    return total, centroid, cov


def _principal_frame(verts: np.ndarray, faces: np.ndarray):
    """``(centre (3,), axes (3, 3) rows e1, e2, n, spans (2,))``; a rotation, n on the faces' side."""
    _, centre, cov = _surface_moments(verts, faces)
    _, vecs = np.linalg.eigh(cov)  # ascending eigenvalues
    e1, e2, n = vecs[:, 2], vecs[:, 1], vecs[:, 0]
    e1 = e1 * _sign_of_largest(e1)
    tri = verts[faces]
    area_normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]).sum(0)
    if float(area_normal @ n) < 0:
        n = -n
    e2 = np.cross(n, e1)
    axes = np.stack([e1, e2, n])
    proj = (verts - centre) @ axes[:2].T
    spans = proj.max(0) - proj.min(0)
    return centre, axes, spans


def _sign_of_largest(vec: np.ndarray) -> float:
    return 1.0 if vec[int(np.argmax(np.abs(vec)))] >= 0 else -1.0


def _signed_areas(verts2d: np.ndarray, faces: np.ndarray) -> np.ndarray:
    a, b, c = verts2d[faces[:, 0]], verts2d[faces[:, 1]], verts2d[faces[:, 2]]
    return 0.5 * ((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1]))


def _remesh(verts: np.ndarray, faces: np.ndarray, spacing: float):
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=verts, face_matrix=faces.astype(np.int32)))
    ms.meshing_isotropic_explicit_remeshing(targetlen=pymeshlab.PureValue(float(spacing)), iterations=10)
    ms.meshing_remove_unreferenced_vertices()
    return ms


def _edges(faces: np.ndarray) -> np.ndarray:
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    return np.unique(np.sort(e, axis=1), axis=0)


def _flatten_lscm(ms, path: Path):
    """Lay a curved sheet flat by LSCM, scaled to keep its area; refuse it if it would stretch."""
    import pymeshlab

    area = float(ms.get_geometric_measures()["surface_area"])
    try:
        ms.compute_texcoord_parametrization_least_squares_conformal_maps()
    except pymeshlab.PyMeshLabException as exc:
        raise InputError(f"{path}: the sheet is not planar and cannot be flattened ({exc})") from None
    mesh = ms.current_mesh()
    if not mesh.has_vertex_tex_coord():
        raise InputError(f"{path}: the sheet is not planar and the flattening gave no coordinates")
    verts = mesh.vertex_matrix().astype(np.float64)
    faces = mesh.face_matrix().astype(np.int64)
    flat = mesh.vertex_tex_coord_matrix().astype(np.float64)
    signed = _signed_areas(flat, faces)
    if signed.sum() < 0:  # LSCM may mirror the layout; mirror it back so the faces stay counter-clockwise
        flat[:, 1] = -flat[:, 1]
        signed = -signed
    if not np.isfinite(flat).all() or signed.sum() <= 0:
        raise InputError(f"{path}: the sheet is not planar and its flattening failed")
    folded = int((signed <= 0).sum())
    if folded:
        raise InputError(f"{path}: the sheet is not planar and its flattening folds over ({folded} faces turn back)")
    flat *= math.sqrt(area / float(signed.sum()))
    edges = _edges(faces)
    ratio = np.linalg.norm(flat[edges[:, 0]] - flat[edges[:, 1]], axis=1) / np.linalg.norm(
        verts[edges[:, 0]] - verts[edges[:, 1]], axis=1
    )
    stretch = float(np.quantile(np.abs(ratio - 1.0), 0.95))
    if stretch > _STRETCH_TOL:
        raise InputError(
            f"{path}: the sheet is not planar and cannot be laid flat without stretching it: 5% of its "
            f"edges change length by more than {100 * stretch:.1f}% (expected at most {100 * _STRETCH_TOL:.0f}%); "
            "a cloth template must be a sheet that lies flat, as a cloth does"
        )
    return flat, faces


def _align_2d(flat: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Rotate a 2D layout (no mirror) onto its area-weighted principal axes, first axis along x."""
    _, centroid, cov = _surface_moments(flat, faces)
    _, vecs = np.linalg.eigh(cov)
    e1 = vecs[:, 1] * _sign_of_largest(vecs[:, 1])
    e2 = np.array([-e1[1], e1[0]])
    return (flat - centroid) @ np.stack([e1, e2]).T
