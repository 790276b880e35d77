"""The cloth template: a triangle mesh with per-vertex UVs and a texture, at rest on the table.

Longer than 400 lines on purpose: the module is one concept, :class:`Template` with its construction
and file I/O, and the private OBJ/PLY checks below serve only :meth:`Template.load`.

The default is the report's 4 x 6 cloth: a regular 21 x 31 vertex grid with spacing 0.2 lying on the
table plane z = 0, centred at the origin, x along the width and y along the height. Vertex
``j * nx + i`` sits at column ``i`` and row ``j`` and has ``uv = (i / (nx - 1), j / (ny - 1))``.
"""

from __future__ import annotations

import functools
import os
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from sft.errors import InputError
from sft.texture import make_texture, sample_texture

__all__ = ["Template", "check_symmetries"]

_MESH_SUFFIXES = (".obj", ".ply")


@dataclass(frozen=True, eq=False)
class Template:
    """A template mesh.

    Attributes:
        verts: (V, 3) float32 rest positions.
        faces: (F, 3) int64 triangles, counter-clockwise seen from the front (+z for a grid).
        uvs: (V, 2) float32 texture coordinates in [0, 1], ``v`` up.
        texture: (Ht, Wt, 3) uint8 RGB image.
        grid_shape: ``(ny, nx)`` when the vertices form a row-major regular grid, else ``None``.
        name: a label written into results.
    """

    verts: torch.Tensor
    faces: torch.Tensor
    uvs: torch.Tensor
    texture: torch.Tensor
    grid_shape: tuple[int, int] | None = None
    name: str = "template"

    def __post_init__(self) -> None:
        for field, value in (("verts", self.verts), ("faces", self.faces), ("uvs", self.uvs), ("texture", self.texture)):
            if not isinstance(value, torch.Tensor):
                raise TypeError(f"Template.{field} must be a torch.Tensor, got {type(value).__name__}")
        if self.verts.ndim != 2 or self.verts.shape[1] != 3 or self.verts.shape[0] < 3:
            raise InputError(f"verts must have shape (V, 3) with V >= 3, got {tuple(self.verts.shape)}")
        if self.faces.ndim != 2 or self.faces.shape[1] != 3 or self.faces.shape[0] < 1:
            raise InputError(f"faces must have shape (F, 3) with F >= 1, got {tuple(self.faces.shape)}")
        if self.faces.dtype != torch.int64:
            raise TypeError(f"faces must be int64, got {self.faces.dtype}")
        if int(self.faces.min()) < 0 or int(self.faces.max()) >= self.verts.shape[0]:
            raise InputError(f"faces index vertices outside [0, {self.verts.shape[0]})")
        if self.uvs.shape != (self.verts.shape[0], 2):
            raise InputError(f"uvs must have shape ({self.verts.shape[0]}, 2), got {tuple(self.uvs.shape)}")
        if self.texture.ndim != 3 or self.texture.shape[2] != 3 or self.texture.dtype != torch.uint8:
            raise InputError(
                f"texture must be a (Ht, Wt, 3) uint8 image, got {tuple(self.texture.shape)} {self.texture.dtype}"
            )
        if not torch.isfinite(self.verts).all() or not torch.isfinite(self.uvs).all():
            raise InputError("verts and uvs must be finite")

    # ----------------------------------------------------------------- construction
    @classmethod
    def grid(
        cls,
        width: float = 4.0,
        height: float = 6.0,
        nx: int = 21,
        ny: int = 31,
        *,
        texture: str | np.ndarray = "textured",
        texture_seed: int = 0,
        texture_px_per_unit: float = 128.0,
    ) -> Template:
        """A flat rectangular grid on z = 0, centred at the origin.

        Args:
            width, height: extent along x and y, in template units.
            nx, ny: vertices along x and y (at least 2 each).
            texture: {'textured', 'plain'} or an (Ht, Wt, 3) uint8 image.
            texture_seed: seed of the procedural texture.
            texture_px_per_unit: resolution of the procedural texture.

        Example:
            >>> t = Template.grid()
            >>> tuple(t.verts.shape), tuple(t.faces.shape)
            ((651, 3), (1200, 3))
        """
        if not (width > 0 and height > 0):
            raise InputError(f"width and height must be positive, got {width} x {height}")
        if int(nx) != nx or int(ny) != ny or nx < 2 or ny < 2:
            raise InputError(f"nx and ny must be integers >= 2, got nx={nx}, ny={ny}")
        nx, ny = int(nx), int(ny)
        u = np.linspace(0.0, 1.0, nx)
        v = np.linspace(0.0, 1.0, ny)
        uu, vv = np.meshgrid(u, v)  # (ny, nx), row j = v index
        uvs = np.stack([uu.ravel(), vv.ravel()], axis=1)
        verts = np.stack([(uvs[:, 0] - 0.5) * width, (uvs[:, 1] - 0.5) * height, np.zeros(nx * ny)], axis=1)
        j, i = np.meshgrid(np.arange(ny - 1), np.arange(nx - 1), indexing="ij")
        v00 = (j * nx + i).ravel()
        v10, v01, v11 = v00 + 1, v00 + nx, v00 + nx + 1
        # Two counter-clockwise triangles per quad (normal +z).
        faces = np.concatenate([np.stack([v00, v10, v11], 1), np.stack([v00, v11, v01], 1)], axis=0)
        if isinstance(texture, str):
            tw = max(8, int(round(width * texture_px_per_unit)))
            th = max(8, int(round(height * texture_px_per_unit)))
            image = make_texture(texture, width=tw, height=th, seed=texture_seed)
        else:
            image = _check_texture_array(texture)
        return cls(
            verts=torch.from_numpy(verts).float(),
            faces=torch.from_numpy(faces).long(),
            uvs=torch.from_numpy(uvs).float(),
            texture=torch.from_numpy(np.ascontiguousarray(image)),
            grid_shape=(ny, nx),
            name=f"grid{width:g}x{height:g}_{nx}x{ny}",
        )

    def with_texture(self, texture: str | np.ndarray, *, seed: int = 0) -> Template:
        """A copy with another texture: {'textured', 'plain'} (same size as now) or an image."""
        if isinstance(texture, str):
            h, w = self.texture.shape[:2]
            image = make_texture(texture, width=w, height=h, seed=seed)
        else:
            image = _check_texture_array(texture)
        return Template(self.verts, self.faces, self.uvs, torch.from_numpy(np.ascontiguousarray(image)), self.grid_shape, self.name)

    def with_verts(self, verts: torch.Tensor) -> Template:
        """A copy whose rest shape is ``verts`` (V, 3) (same topology, UVs and texture)."""
        return Template(torch.as_tensor(verts, dtype=torch.float32).cpu(), self.faces, self.uvs, self.texture, self.grid_shape, self.name)

    # ----------------------------------------------------------------- derived quantities
    @property
    def num_verts(self) -> int:
        return int(self.verts.shape[0])

    @property
    def num_faces(self) -> int:
        return int(self.faces.shape[0])

    @functools.cached_property
    def edges(self) -> torch.Tensor:
        """(E, 2) int64 unique undirected edges, ``i < j``."""
        from sft.geometry import mesh_edges

        return mesh_edges(self.faces)

    @functools.cached_property
    def rest_edge_lengths(self) -> torch.Tensor:
        """(E,) float32 edge lengths at rest."""
        from sft.geometry import edge_lengths

        return edge_lengths(self.verts[None], self.edges)[0]

    @functools.cached_property
    def neighbors(self) -> tuple[torch.Tensor, torch.Tensor]:
        """One-ring adjacency padded to the largest valence: ``(idx (V, K) int64, mask (V, K) bool)``."""
        from sft.geometry import vertex_neighbors

        return vertex_neighbors(self.faces, self.num_verts)

    @property
    def size(self) -> tuple[float, float]:
        """Extent of the rest sheet: (width, height) for a grid, else its two principal spans."""
        if self.grid_shape is not None:
            return self._grid_size()
        centred = self.verts.double() - self.verts.double().mean(0)
        # The two largest principal spans of the rest shape are the sheet's sides.
        _, _, vt = torch.linalg.svd(centred, full_matrices=False)
        proj = centred @ vt[:2].T
        span = (proj.max(0).values - proj.min(0).values).tolist()
        return float(span[0]), float(span[1])

    def _grid_size(self) -> tuple[float, float]:
        ny, nx = self.grid_shape
        grid = self.verts.double().reshape(ny, nx, 3)
        width = float((grid[:, -1] - grid[:, 0]).norm(dim=-1).mean())
        height = float((grid[-1] - grid[0]).norm(dim=-1).mean())
        return width, height

    @property
    def shorter_side(self) -> float:
        """The shorter side of the cloth; errors are also reported as a fraction of it."""
        return float(min(self.size))

    def texture_tensor(self, *, device: torch.device | str | None = None, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """Texture as a (3, Ht, Wt) float tensor in [0, 1]."""
        return (self.texture.permute(2, 0, 1).to(device=device, dtype=dtype) / 255.0).contiguous()

    @property
    def is_plain(self) -> bool:
        """Whether the texture is one colour (a plain, untextured cloth: nothing to match)."""
        return bool((self.texture == self.texture[:1, :1]).all())

    def symmetries(self) -> torch.Tensor:
        """(S, V) int64 vertex relabellings under which the flat rest template looks the same.

        Each row is a permutation ``p`` with ``verts[p] = c + A (verts - c)`` (vertex ``i`` goes to
        the rest position of vertex ``p[i]``), ``c`` the centre of the sheet and ``A`` a rigid map of
        the sheet's plane onto itself, and such that the texture does not tell the two labellings
        apart. A shape ``X`` (V, 3) and ``X[p]`` are then the same cloth as a camera sees it, so an
        error is only defined up to these relabellings (see
        :func:`sft.eval.metrics.symmetric_vertex_errors`). Row 0 is the identity.

        The candidates, with ``x`` along the grid's rows (the width) and ``y`` along its columns, and
        the UV map ``uv_i -> uv_{p[i]}`` that each induces on :meth:`grid`'s layout; the rows kept come
        in this order (so row 1 is not always the half turn):

        ===  ==========================  ================  ==================
        #    map                         ``(x, y) ->``     ``(u, v) ->``
        ===  ==========================  ================  ==================
        0    identity                    ``(x, y)``        ``(u, v)``
        1    half turn                   ``(-x, -y)``      ``(1 - u, 1 - v)``
        2    mirror across the y axis    ``(-x, y)``       ``(1 - u, v)``
        3    mirror across the x axis    ``(x, -y)``       ``(u, 1 - v)``
        4    quarter turn (ccw)          ``(-y, x)``       ``(1 - v, u)``
        5    quarter turn (cw)           ``(y, -x)``       ``(v, 1 - u)``
        6    diagonal mirror             ``(y, x)``        ``(v, u)``
        7    anti-diagonal mirror        ``(-y, -x)``      ``(1 - v, 1 - u)``
        ===  ==========================  ================  ==================

        Rows 4-7 are tried only on a square grid (``nx == ny``). A candidate is kept when

        - it maps the rest positions onto the rest positions (to 1e-4 of the shorter side): a
          rectangle keeps 0-3, a square with equal spacing all 8;
        - its UV map is affine and the texture, resampled under it, equals itself: both are sampled
          at 64 x 64 points of the UV footprint after an area resize of the image to about 64 pixels
          across it, and the mean absolute difference must be at most 2.5 grey levels of 255. A plain
          texture keeps every candidate, :func:`sft.texture.make_texture`'s ``'textured'`` pattern
          only the identity, a border along one side only the mirror that keeps that side in place.

        Mirrors are included: a mirrored labelling of a flat sheet is the same surface seen from its
        other side (its face normals reversed, as after turning the cloth over). On a cloth whose back
        looks like its front under the texture's symmetry, as a plain one, it is as valid a labelling
        of what the camera sees as a turn.

        A template that is not a grid (``grid_shape`` None) or whose rest shape is not planar has only
        the identity. The result is computed once per template and shared: do not modify it.
        """
        return self._symmetry_table[0]

    def symmetry_maps(self) -> torch.Tensor:
        """(S, 2, 2) float64: the map ``A`` of each row of :meth:`symmetries`, in the same order (the
        table there), acting on the sheet's plane coordinates (``x`` along the grid's rows, about
        its centre). The identity alone where :meth:`symmetries` has only the identity. Shared: do
        not modify it."""
        return self._symmetry_table[1]

    @functools.cached_property
    def _symmetry_table(self) -> tuple[torch.Tensor, torch.Tensor]:
        identity = torch.arange(self.num_verts, dtype=torch.int64)[None]
        eye = torch.eye(2, dtype=torch.float64)[None]
        if self.grid_shape is None:
            return identity, eye
        side = self.shorter_side
        if not side > 0:
            return identity, eye
        local = _plane_coordinates(self.verts, self.grid_shape, tol=_SYMMETRY_TOL * side)
        if local is None:
            return identity, eye
        rows, maps = [identity[0]], [eye[0]]
        for matrix, perm in _grid_candidates(*self.grid_shape)[1:]:
            a = torch.tensor(matrix, dtype=torch.float64)
            if float((local[perm] - local @ a.T).abs().max()) > _SYMMETRY_TOL * side:
                continue
            if _texture_invariant(self.texture, self.uvs, perm):
                rows.append(perm)
                maps.append(a)
        return torch.stack(rows), torch.stack(maps)

    # ----------------------------------------------------------------- I/O
    @classmethod
    def load(cls, path: str | os.PathLike, *, texture: str | np.ndarray | None = None) -> Template:
        """Load a triangle mesh with UVs (OBJ or PLY) through pymeshlab.

        Per-corner (wedge) UVs that disagree at a vertex (a UV seam) are split into separate vertices,
        since the template needs one UV per vertex. ``texture`` ({'textured', 'plain'} or an image), when
        given, is used; otherwise the texture named by the file (an OBJ's material or a PLY's
        ``TextureFile`` comment) is read, and a file that names none gives a plain (one-colour)
        template: nothing is known of its look, so no texture pattern is made up for it.

        Raises:
            InputError: the file does not exist, is not a triangle mesh, or has no UVs.
        """
        import pymeshlab

        path = Path(path)
        if not path.is_file():
            raise InputError(f"{path}: no such mesh file")
        if path.suffix.lower() not in _MESH_SUFFIXES:
            raise InputError(f"{path}: unsupported mesh format {path.suffix!r}; expected one of {_MESH_SUFFIXES}")
        _check_mesh_file(path, triangles=True)
        ms = pymeshlab.MeshSet()
        try:
            ms.load_new_mesh(str(path))
        except (pymeshlab.PyMeshLabException, MemoryError, ValueError) as exc:  # C++ bad_alloc, length_error
            raise InputError(f"{path}: cannot read mesh ({exc})") from None
        mesh = ms.current_mesh()
        verts = mesh.vertex_matrix()
        faces = mesh.face_matrix().astype(np.int64)
        if faces.shape[0] == 0:
            raise InputError(f"{path}: the mesh has no faces")
        if mesh.has_vertex_tex_coord():
            uvs = mesh.vertex_tex_coord_matrix()
        elif mesh.has_wedge_tex_coord():
            verts, faces, uvs = _split_uv_seams(verts, faces, mesh.wedge_tex_coord_matrix().reshape(-1, 3, 2))
        else:
            raise InputError(f"{path}: the mesh has no UV coordinates (a template needs one UV per vertex)")
        image = None
        if texture is not None:
            image = make_texture(texture) if isinstance(texture, str) else _check_texture_array(texture)
        else:
            for name in mesh.textures():
                candidate = (path.parent / name) if not Path(name).is_absolute() else Path(name)
                if candidate.is_file():
                    bgr = cv2.imread(str(candidate), cv2.IMREAD_COLOR)
                    if bgr is None:
                        raise InputError(f"{candidate}: cannot decode the texture image")
                    image = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
                    break
            if image is None:
                image = make_texture("plain")
        verts_t = torch.from_numpy(np.ascontiguousarray(verts)).float()
        uvs_t = torch.from_numpy(np.ascontiguousarray(uvs)).float()
        if not (torch.isfinite(verts_t).all() and torch.isfinite(uvs_t).all()):
            raise InputError(f"{path}: vertex or UV coordinates are NaN, inf or beyond float32")
        return cls(
            verts=verts_t,
            faces=torch.from_numpy(np.ascontiguousarray(faces)),
            uvs=uvs_t,
            texture=torch.from_numpy(np.ascontiguousarray(image)),
            grid_shape=_infer_grid(verts_t, uvs_t),
            name=path.stem,
        )

    def save(self, path: str | os.PathLike, *, verts: torch.Tensor | None = None) -> Path:
        """Write the mesh (OBJ with material, or PLY) with UVs and the texture PNG beside it.

        Args:
            path: ``*.obj`` or ``*.ply``.
            verts: (V, 3) positions to write instead of the rest shape (a fitted cloth).

        Every file is written to a temporary name and renamed, so a crash leaves no partial file.
        """
        import pymeshlab

        path = Path(path)
        suffix = path.suffix.lower()
        if suffix not in _MESH_SUFFIXES:
            raise InputError(f"mesh path must end in one of {_MESH_SUFFIXES}, got {path.name!r}")
        positions = self.verts if verts is None else torch.as_tensor(verts)
        if positions.shape != self.verts.shape:
            raise InputError(f"verts must have shape {tuple(self.verts.shape)}, got {tuple(positions.shape)}")
        if not torch.isfinite(positions).all():
            raise InputError("verts must be finite to be saved")
        path.parent.mkdir(parents=True, exist_ok=True)
        texture_name = f"{path.stem}_texture.png"
        with tempfile.TemporaryDirectory(dir=path.parent, prefix=f".{path.stem}.") as tmp:
            tmp = Path(tmp)
            cv2.imwrite(str(tmp / texture_name), cv2.cvtColor(self.texture.numpy(), cv2.COLOR_RGB2BGR))
            faces = self.faces.numpy().astype(np.int32)
            mesh = pymeshlab.Mesh(
                vertex_matrix=positions.detach().cpu().double().numpy(),
                face_matrix=faces,
                v_tex_coords_matrix=self.uvs.double().numpy(),
            )
            ms = pymeshlab.MeshSet()
            ms.add_mesh(mesh, path.stem)
            # Wedge UVs through the filter, which also sets the per-face texture index that makes the
            # OBJ writer emit `map_Kd`; the texture is referenced by its base name, beside the mesh.
            ms.apply_filter("compute_texcoord_transfer_vertex_to_wedge")
            ms.set_texture_per_mesh(textname=str(tmp / texture_name))
            if suffix == ".obj":
                ms.save_current_mesh(
                    str(tmp / path.name), save_vertex_color=False, save_vertex_normal=False, save_wedge_texcoord=True
                )
            else:
                ms.save_current_mesh(
                    str(tmp / path.name), save_vertex_color=False, save_vertex_quality=False, save_wedge_texcoord=False
                )
            for produced in sorted(tmp.iterdir()):
                os.replace(produced, path.parent / produced.name)
        return path


_SYMMETRY_TOL = 1e-4  # of the shorter side: rest positions that a symmetry must map onto each other
_TEXTURE_SAMPLES = 64  # points per side at which the texture is compared under a symmetry
_TEXTURE_TOL = 2.5  # mean absolute difference, in grey levels of 255, that a texture symmetry allows


def _grid_candidates(ny: int, nx: int) -> list[tuple[tuple[tuple[int, int], tuple[int, int]], torch.Tensor]]:
    """The dihedral maps ``A`` (2 x 2, acting on ``(x, y)``) of :meth:`Template.symmetries`, each with
    its permutation of the row-major grid (vertex ``j * nx + i`` at column ``i`` and row ``j``)."""
    j, i = np.meshgrid(np.arange(ny), np.arange(nx), indexing="ij")
    i, j = i.ravel(), j.ravel()
    cands = [
        (((1, 0), (0, 1)), i, j),
        (((-1, 0), (0, -1)), nx - 1 - i, ny - 1 - j),
        (((-1, 0), (0, 1)), nx - 1 - i, j),
        (((1, 0), (0, -1)), i, ny - 1 - j),
    ]
    if nx == ny:
        n = nx
        cands += [
            (((0, -1), (1, 0)), n - 1 - j, i),
            (((0, 1), (-1, 0)), j, n - 1 - i),
            (((0, 1), (1, 0)), j, i),
            (((0, -1), (-1, 0)), n - 1 - j, n - 1 - i),
        ]
    return [(a, torch.from_numpy(jj * nx + ii).long()) for a, ii, jj in cands]


def _plane_coordinates(verts: torch.Tensor, grid_shape: tuple[int, int], *, tol: float) -> torch.Tensor | None:
    """(V, 2) float64 coordinates of a grid's vertices in its plane about their mean, ``x`` along
    the grid's rows; None when the vertices are farther than ``tol`` from that plane."""
    ny, nx = grid_shape
    v = verts.double()
    grid = v.reshape(ny, nx, 3)
    centred = v - v.mean(0)
    ex = (grid[:, -1] - grid[:, 0]).mean(0)
    ey = (grid[-1] - grid[0]).mean(0)
    normal = torch.linalg.cross(ex, ey)
    if not (float(ex.norm()) > 0 and float(normal.norm()) > 1e-12 * float(ex.norm() * ey.norm())):
        return None
    ex, normal = ex / ex.norm(), normal / normal.norm()
    if float((centred @ normal).abs().max()) > tol:
        return None
    ey = torch.linalg.cross(normal, ex)
    return torch.stack([centred @ ex, centred @ ey], 1)


def _texture_invariant(texture: torch.Tensor, uvs: torch.Tensor, perm: torch.Tensor) -> bool:
    """Whether the texture equals itself under the affine UV map ``uv_i -> uv_{perm[i]}``."""
    uv = uvs.double()
    design = torch.cat([uv, torch.ones_like(uv[:, :1])], 1)
    target = uv[perm]
    affine = torch.linalg.lstsq(design, target).solution  # (3, 2)
    if float((design @ affine - target).abs().max()) > 1e-4:
        return False  # not an affine UV map: the texture cannot be resampled under it
    if (texture == texture[:1, :1]).all():
        return True
    lo, hi = uv.min(0).values, uv.max(0).values
    span = (hi - lo).clamp_min(1e-3)
    h, w = texture.shape[:2]
    size = (min(w, max(8, int(np.ceil(_TEXTURE_SAMPLES / float(span[0]))))),
            min(h, max(8, int(np.ceil(_TEXTURE_SAMPLES / float(span[1]))))))
    small = cv2.resize(texture.numpy().astype(np.float32), size, interpolation=cv2.INTER_AREA)
    image = torch.from_numpy(small).double().permute(2, 0, 1)
    steps = (torch.arange(_TEXTURE_SAMPLES, dtype=torch.float64) + 0.5) / _TEXTURE_SAMPLES
    gv, gu = torch.meshgrid(steps, steps, indexing="ij")
    q = lo + torch.stack([gu.ravel(), gv.ravel()], 1) * (hi - lo)
    moved = torch.cat([q, torch.ones_like(q[:, :1])], 1) @ affine
    here, there = sample_texture(image, q[None])[0], sample_texture(image, moved[None])[0]
    return float((here - there).abs().mean()) <= _TEXTURE_TOL


def _check_texture_array(texture: np.ndarray) -> np.ndarray:
    image = np.asarray(texture)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise InputError(f"texture image must be (Ht, Wt, 3) uint8, got {image.shape} {image.dtype}")
    return image


def _check_mesh_file(path: Path, *, triangles: bool) -> None:
    """What pymeshlab's readers do not check, for OBJ and PLY (other formats pass unchecked)."""
    suffix = path.suffix.lower()
    if suffix == ".obj":
        _check_obj_faces(path, triangles=triangles)
    elif suffix == ".ply":
        _check_ply_counts(path)


def _check_obj_faces(path: Path, *, triangles: bool) -> None:
    """Refuse face indices that do not name a vertex (texture coordinate, normal) defined above.

    pymeshlab's reader lets ``0`` and the index one past the end through, then reads past its arrays
    and crashes (a segmentation fault). Lines are split as that reader does: at ``\\n``, words at
    spaces, tabs and ``\\r``. With ``triangles``, polygon faces are refused instead of letting the
    reader triangulate them silently.
    """
    counts = {"v": 0, "vt": 0, "vn": 0}
    with open(path, encoding="latin-1", newline="\n") as fh:
        for lineno, line in enumerate(fh, 1):
            words = [w for w in re.split(r"[ \t\r\n]+", line) if w]
            if words[:1] in (["v"], ["vt"], ["vn"]):
                counts[words[0]] += 1
            if words[:1] != ["f"]:
                continue
            if triangles and len(words) != 4:
                raise InputError(
                    f"{path}:{lineno}: face with {len(words) - 1} vertices; the template must be a triangle mesh"
                )
            for corner in words[1:]:
                for index, kind in zip(corner.split("/"), ("v", "vt", "vn")):
                    n = counts[kind]
                    if index and not (index.lstrip("-").isdigit() and 1 <= abs(int(index)) <= n):
                        raise InputError(
                            f"{path}:{lineno}: face index {index!r} does not name one of the {n} '{kind}' lines "
                            "above it (OBJ counts from 1, or back from -1)"
                        )


_PLY_TYPE_BYTES = {
    "char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2, "uint16": 2,
    "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8,
}


def _check_ply_counts(path: Path) -> None:
    """Refuse a header without ``end_header``, or whose element counts are not integers or need more
    bytes than the file has: the reader allocates for the declared counts first (a forged header
    can ask for gigabytes)."""
    with open(path, "rb") as fh:
        head = fh.read(1 << 16)
    if not head.startswith(b"ply"):
        return  # not a PLY: the reader says so
    end = head.find(b"end_header")
    if end < 0:  # the reader crashes on a header cut short after an `element` line
        raise InputError(f"{path}: cannot read the mesh (the PLY header has no end_header: truncated?)")
    lines = head[:end].decode("ascii", errors="replace").splitlines()
    binary = not any(line.split()[:2] == ["format", "ascii"] for line in lines)
    needed, count = 0, 0
    for line in lines:
        words = line.split()
        if words[:1] == ["element"] and len(words) == 3:
            if not words[2].isdigit():
                raise InputError(f"{path}: cannot read the mesh (PLY element count {words[2]!r} is not a non-negative integer)")
            count = int(words[2])
        elif words[:1] == ["property"] and len(words) >= 3:
            # At least a byte per value in ASCII; in binary a list takes at least its length field.
            needed += count * (_PLY_TYPE_BYTES.get(words[2] if words[1] == "list" else words[1], 1) if binary else 1)
    size = path.stat().st_size
    if needed > size:
        raise InputError(
            f"{path}: cannot read the mesh (the PLY header declares elements of at least {needed} bytes but the "
            f"file has {size}: truncated, or wrong element counts)"
        )


def _split_uv_seams(verts: np.ndarray, faces: np.ndarray, wedge_uv: np.ndarray):
    """Give every (vertex, UV) pair its own vertex, so UVs become per-vertex."""
    keys = np.concatenate([faces.reshape(-1, 1).astype(np.float64), wedge_uv.reshape(-1, 2)], axis=1)
    unique, inverse = np.unique(keys, axis=0, return_inverse=True)
    new_faces = inverse.reshape(-1, 3).astype(np.int64)
    return verts[unique[:, 0].astype(np.int64)], new_faces, unique[:, 1:]


def _infer_grid(verts: torch.Tensor, uvs: torch.Tensor) -> tuple[int, int] | None:
    """``(ny, nx)`` when the UVs are a row-major lattice (as :meth:`Template.grid` writes), else None."""
    u = torch.unique(torch.round(uvs[:, 0].double() * 1e5))
    v = torch.unique(torch.round(uvs[:, 1].double() * 1e5))
    nx, ny = len(u), len(v)
    if nx < 2 or ny < 2 or nx * ny != uvs.shape[0]:
        return None
    expected = torch.stack(torch.meshgrid(v, u, indexing="ij")[::-1], -1).reshape(-1, 2)
    found = torch.round(uvs.double() * 1e5)
    return (ny, nx) if torch.equal(found, expected) else None


def check_symmetries(symmetries, num_verts: int) -> None:
    """Raise :class:`InputError` unless ``symmetries`` is an (S, V) int64 tensor of vertex indices
    with S >= 1 and V = ``num_verts`` (as :meth:`Template.symmetries` gives)."""
    v = num_verts
    if (not isinstance(symmetries, torch.Tensor) or symmetries.ndim != 2 or symmetries.shape[0] < 1
            or symmetries.shape[1] != v or symmetries.dtype != torch.int64):
        got = (tuple(symmetries.shape), symmetries.dtype) if isinstance(symmetries, torch.Tensor) else type(symmetries).__name__
        raise InputError(f"symmetries must be an (S, {v}) int64 tensor with S >= 1, got {got}")
    if int(symmetries.min()) < 0 or int(symmetries.max()) >= v:
        raise InputError(f"symmetries must index vertices in [0, {v}), got values in [{int(symmetries.min())}, {int(symmetries.max())}]")
