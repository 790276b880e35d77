"""`sft template grid` and `sft template from-mesh` (sft.template_from_mesh), run through the click CLI."""

from __future__ import annotations

import cv2
import numpy as np
import pymeshlab
import pytest
from click.testing import CliRunner
from scipy.spatial import Delaunay

import sft
from sft.errors import InputError
from sft.template_from_mesh import grid_template, template_from_mesh
from sft_cli.main import cli


def _run(*args: str):
    return CliRunner().invoke(cli, ["template", *args])


def _save_mesh(path, verts, faces):
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=np.asarray(verts, np.float64), face_matrix=np.asarray(faces, np.int32)))
    ms.save_current_mesh(str(path), save_vertex_color=False, save_vertex_normal=False)
    return path


def _rotation(ax: float, ay: float, az: float) -> np.ndarray:
    cx, sx, cy, sy, cz, sz = np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay), np.cos(az), np.sin(az)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


def _rectangle_points(width: float, height: float, seed: int = 0) -> np.ndarray:
    """Points on a width x height rectangle: the sides sampled evenly, the inside jittered."""
    rng = np.random.default_rng(seed)
    xs, ys = np.linspace(0, width, 9), np.linspace(0, height, 13)
    boundary = [(x, 0.0) for x in xs] + [(x, height) for x in xs]
    boundary += [(0.0, y) for y in ys[1:-1]] + [(width, y) for y in ys[1:-1]]
    inner = np.stack(np.meshgrid(np.linspace(0.15, width - 0.15, 8), np.linspace(0.15, height - 0.15, 12)), -1)
    inner = inner.reshape(-1, 2) + rng.uniform(-0.08, 0.08, (96, 2))
    return np.concatenate([np.array(boundary), inner])


def _ccw(points2d: np.ndarray, faces: np.ndarray) -> np.ndarray:
    a, b, c = (points2d[faces[:, k]] for k in range(3))
    cw = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1]) < 0
    faces = faces.copy()
    faces[cw] = faces[cw][:, [0, 2, 1]]
    return faces


def _area_and_normals(verts: np.ndarray, faces: np.ndarray):
    tri = verts[faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    return 0.5 * np.linalg.norm(cross, axis=1).sum(), cross


def _tilted_sheet(path, *, winding: str = "ccw", bump: float = 0.0):
    """An irregular (jittered Delaunay) 2 x 3 rectangle, tilted and shifted in 3D, as a file without UVs.

    ``winding``: {'ccw', 'cw', 'mixed'} face orientation before the tilt; ``bump``: height of a smooth bump.
    """
    points = _rectangle_points(2.0, 3.0)
    faces = _ccw(points, Delaunay(points).simplices)
    if winding == "cw":
        faces = faces[:, [0, 2, 1]]
    elif winding == "mixed":
        flip = np.random.default_rng(1).random(len(faces)) < 0.3
        faces[flip] = faces[flip][:, [0, 2, 1]]
    heights = bump * np.sin(np.pi * points[:, 0] / 2.0) * np.sin(np.pi * points[:, 1] / 3.0)
    verts = np.column_stack([points, heights]) @ _rotation(0.5, -0.35, 0.9).T + [1.0, 2.0, 3.0]
    return _save_mesh(path, verts, faces)


@pytest.fixture
def tilted_sheet(tmp_path):
    return _tilted_sheet(tmp_path / "scan.ply")


def _grid_mesh(nx: int, ny: int, width: float, height: float):
    t = sft.Template.grid(width, height, nx, ny, texture="plain", texture_px_per_unit=4)
    return t.verts.double().numpy() + [width / 2, height / 2, 0.0], t.faces.numpy()


# --------------------------------------------------------------------------- grid
def test_grid_smoke(tmp_path):
    res = _run("grid", "--width", "4", "--height", "6", "--spacing", "0.2", "--out", str(tmp_path / "t.obj"))
    assert res.exit_code == 0, res.output
    assert "651 vertices, 1200 faces, size 4 x 6" in res.output
    assert "edge length mean" in res.output
    back = sft.Template.load(tmp_path / "t.obj")
    assert back.num_verts == 21 * 31 and back.grid_shape == (31, 21)
    assert back.size == pytest.approx((4.0, 6.0), abs=1e-5)
    assert float(back.rest_edge_lengths.min()) == pytest.approx(0.2, abs=1e-5)
    assert float(back.verts[:, 2].abs().max()) == 0.0


def test_grid_texture_file(tmp_path):
    image = np.random.default_rng(0).integers(0, 256, (24, 16, 3), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "photo.png"), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    out = tmp_path / "t.ply"
    res = _run("grid", "--width", "1", "--height", "1.5", "--spacing", "0.5", "--texture", str(tmp_path / "photo.png"), "--out", str(out))
    assert res.exit_code == 0, res.output
    back = sft.Template.load(out)
    assert back.grid_shape == (4, 3)
    np.testing.assert_array_equal(back.texture.numpy(), image)


@pytest.mark.parametrize(
    "args, message",
    [
        (("--width", "4", "--height", "6", "--spacing", "0.3"), "width 4 is not a multiple of the spacing 0.3"),
        (("--width", "4", "--height", "6.1", "--spacing", "0.2"), "height 6.1 is not a multiple of the spacing 0.2"),
        (("--width", "4", "--height", "6", "--spacing", "0"), "spacing must be a positive number"),
        (("--width", "4", "--height", "6", "--spacing", "-0.2"), "spacing must be a positive number"),
        (("--width", "100", "--height", "100", "--spacing", "0.1"), "more than 100000"),
        (("--width", "4", "--height", "6", "--spacing", "0.2", "--texture", "stripes"), "no such texture image"),
    ],
)
def test_grid_exception(tmp_path, args, message):
    res = _run("grid", *args, "--out", str(tmp_path / "t.obj"))
    assert res.exit_code == 2 and message in res.output, res.output
    assert not (tmp_path / "t.obj").exists()


def test_grid_exception_library():
    with pytest.raises(ValueError, match="at least 2 vertices per side"):
        grid_template(1e-9, 1.0, 1.0)
    assert grid_template(4.0, 6.0, 0.2).grid_shape == (31, 21)  # 4 / 0.2 is not exact in floating point


def test_grid_no_overwrite(tmp_path):
    out = tmp_path / "t.obj"
    assert _run("grid", "--width", "2", "--height", "3", "--spacing", "0.5", "--out", str(out)).exit_code == 0
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    res = _run("grid", "--width", "2", "--height", "3", "--spacing", "0.25", "--out", str(out))
    assert res.exit_code == 2 and "already exist" in res.output and "--overwrite" in res.output
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before
    res = _run("grid", "--width", "2", "--height", "3", "--spacing", "0.25", "--out", str(out), "--overwrite")
    assert res.exit_code == 0, res.output
    assert sft.Template.load(out).grid_shape == (13, 9)


# --------------------------------------------------------------------------- from-mesh
@pytest.mark.parametrize("winding", ["ccw", "cw", "mixed"])
def test_from_mesh_irregular_flat(tmp_path, winding):
    out = tmp_path / "t.obj"
    mesh = _tilted_sheet(tmp_path / "scan.ply", winding=winding)
    res = _run("from-mesh", str(mesh), "--spacing", "0.15", "--out", str(out))
    assert res.exit_code == 0, res.output
    assert "edge length mean" in res.output
    t = sft.Template.load(out)
    verts, faces = t.verts.double().numpy(), t.faces.numpy()
    assert t.grid_shape is None
    assert np.abs(verts[:, 2]).max() < 1e-6  # on the table plane
    lo, hi = verts.min(0), verts.max(0)
    np.testing.assert_allclose((lo + hi)[:2] / 2, 0.0, atol=1e-5)  # centred at the origin
    np.testing.assert_allclose(hi[:2] - lo[:2], [3.0, 2.0], rtol=0.02)  # u / x along the longer side
    area, normals = _area_and_normals(verts, faces)
    assert area == pytest.approx(6.0, rel=0.02)
    assert (normals[:, 2] > 0).all()  # counter-clockwise seen from +z
    uvs = t.uvs.numpy()
    assert uvs.min() >= 0.0 and uvs.max() <= 1.0
    np.testing.assert_allclose(uvs.min(0), 0.0, atol=1e-6)
    np.testing.assert_allclose(uvs.max(0), 1.0, atol=1e-6)
    # planar UVs: u, v are the normalised x, y
    np.testing.assert_allclose(uvs, (verts[:, :2] - lo[:2]) / (hi - lo)[:2], atol=1e-5)
    lengths = t.rest_edge_lengths.numpy()
    assert 0.15 / 2.5 < lengths.min() and lengths.max() < 2 * 0.15
    assert lengths.mean() == pytest.approx(0.15, rel=0.2)


def test_from_mesh_near_planar(tmp_path):
    # A bump of 0.04 (1.3% of the extent) is projected away: the template lies exactly on z = 0.
    t = template_from_mesh(_tilted_sheet(tmp_path / "bump.obj", bump=0.04), spacing=0.15)
    verts = t.verts.double().numpy()
    assert np.abs(verts[:, 2]).max() == 0.0
    area, normals = _area_and_normals(verts, t.faces.numpy())
    assert area == pytest.approx(6.0, rel=0.02) and (normals[:, 2] > 0).all()


def test_from_mesh_default_spacing(tilted_sheet):
    t = template_from_mesh(tilted_sheet, texture="plain")
    # 1/20 of the shorter side, 2
    assert float(t.rest_edge_lengths.mean()) == pytest.approx(0.1, rel=0.2)
    assert t.name == "scan" and t.texture.shape[1] > t.texture.shape[0]  # texture as wide as the sheet


def test_from_mesh_curved_developable(tmp_path):
    # A 2 x 3 sheet bent round a cylinder of radius 1 lies flat again without stretching.
    verts, faces = _grid_mesh(21, 31, 2.0, 3.0)
    bent = np.column_stack([np.sin(verts[:, 0]), verts[:, 1], 1.0 - np.cos(verts[:, 0])])
    t = template_from_mesh(_save_mesh(tmp_path / "bent.obj", bent, faces), spacing=0.1)
    flat, faces = t.verts.double().numpy(), t.faces.numpy()
    area, normals = _area_and_normals(flat, faces)
    assert np.abs(flat[:, 2]).max() < 1e-6 and (normals[:, 2] > 0).all()
    assert area == pytest.approx(6.0, rel=0.02)
    np.testing.assert_allclose(flat.max(0)[:2] - flat.min(0)[:2], [3.0, 2.0], rtol=0.03)


def test_from_mesh_exception_stretch(tmp_path):
    ms = pymeshlab.MeshSet()
    ms.create_sphere_cap(angle=170)  # nearly a hemisphere: does not flatten
    ms.save_current_mesh(str(tmp_path / "cap.ply"))
    with pytest.raises(InputError, match="cannot be laid flat without stretching"):
        template_from_mesh(tmp_path / "cap.ply")


def test_from_mesh_exception_closed(tmp_path):
    ms = pymeshlab.MeshSet()
    ms.create_sphere(subdiv=2)
    ms.save_current_mesh(str(tmp_path / "ball.ply"))
    out = tmp_path / "t.obj"
    res = _run("from-mesh", str(tmp_path / "ball.ply"), "--out", str(out))
    assert res.exit_code == 2 and "closed surface" in res.output, res.output
    assert not out.exists()


def test_from_mesh_exception_non_manifold(tmp_path):
    # Three triangles on one edge: not a single-layer sheet.
    verts = [[0, 0, 0], [1, 0, 0], [0.5, 1, 0], [0.5, -1, 0], [0.5, 0, 1]]
    path = _save_mesh(tmp_path / "fin.ply", verts, [[0, 1, 2], [1, 0, 3], [0, 1, 4]])
    with pytest.raises(InputError, match="non-manifold edges"):
        template_from_mesh(path)


def test_from_mesh_exception_two_pieces(tmp_path):
    verts, faces = _grid_mesh(3, 3, 1.0, 1.0)
    both = _save_mesh(tmp_path / "two.ply", np.concatenate([verts, verts + [2.0, 0, 0]]), np.concatenate([faces, faces + 9]))
    with pytest.raises(InputError, match="2 separate pieces"):
        template_from_mesh(both)


def test_from_mesh_exception_corrupt(tmp_path):
    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\n\x00\x01garbage")
    with pytest.raises(InputError, match=r"bad\.ply: cannot read the mesh"):
        template_from_mesh(bad)
    res = _run("from-mesh", str(bad), "--out", str(tmp_path / "t.obj"))
    assert res.exit_code == 2 and "cannot read the mesh" in res.output
    with pytest.raises(InputError, match="no such mesh file"):
        template_from_mesh(tmp_path / "missing.ply")


def test_from_mesh_exception_spacing(tilted_sheet):
    with pytest.raises(InputError, match="too coarse"):
        template_from_mesh(tilted_sheet, spacing=1.5)
    with pytest.raises(InputError, match="more than 100000"):
        template_from_mesh(tilted_sheet, spacing=0.005)
    with pytest.raises(ValueError, match="spacing must be a positive number"):
        template_from_mesh(tilted_sheet, spacing=-1.0)


def test_from_mesh_no_overwrite(tmp_path, tilted_sheet):
    out = tmp_path / "t.ply"
    assert _run("from-mesh", str(tilted_sheet), "--out", str(out)).exit_code == 0
    before = out.read_bytes()
    res = _run("from-mesh", str(tilted_sheet), "--spacing", "0.2", "--out", str(out))
    assert res.exit_code == 2 and "already exist" in res.output
    assert out.read_bytes() == before
