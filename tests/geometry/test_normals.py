import math

import pytest
import torch

from sft.geometry import face_areas, face_normals, vertex_normals


def _sub(a, b):
    return [a[0] - b[0], a[1] - b[1], a[2] - b[2]]


def _cross(a, b):
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


def _unit(a):
    n = math.sqrt(sum(x * x for x in a))
    return [x / n for x in a] if n > 0 else [0.0, 0.0, 0.0]


def _face_normals_reference(verts, faces):
    """Raw cross products (p1 - p0) x (p2 - p0), one Python loop per face."""
    p = verts.tolist()
    return [_cross(_sub(p[f[1]], p[f[0]]), _sub(p[f[2]], p[f[0]])) for f in faces.tolist()]


def _vertex_normals_reference(verts, faces):
    """Sum of area * unit face normal over the incident faces, normalised."""
    acc = [[0.0, 0.0, 0.0] for _ in range(verts.shape[0])]
    for f, n in zip(faces.tolist(), _face_normals_reference(verts, faces)):
        area = 0.5 * math.sqrt(sum(x * x for x in n))
        u = _unit(n)
        for i in f:
            acc[i] = [acc[i][k] + area * u[k] for k in range(3)]
    return [_unit(a) for a in acc]


class TestFaceNormals:
    def test_smoke(self):
        verts = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]])
        torch.testing.assert_close(face_normals(verts, torch.tensor([[0, 1, 2]])), torch.tensor([[[0.0, 0, 1]]]))
        torch.testing.assert_close(face_normals(verts, torch.tensor([[0, 2, 1]])), torch.tensor([[[0.0, 0, -1]]]))

    def test_against_reference(self, noisy_grid):
        verts, faces, _ = noisy_grid
        ref = torch.tensor(_face_normals_reference(verts[0], faces), dtype=torch.float64)
        torch.testing.assert_close(face_normals(verts, faces, normalize=False)[0], ref)
        torch.testing.assert_close(face_normals(verts, faces)[0], ref / ref.norm(dim=-1, keepdim=True))

    def test_tilted_plane(self, grid):
        # z = a x + b y has the normal (-a, -b, 1) / sqrt(a^2 + b^2 + 1)
        verts, faces, _ = grid(4, 5, 0.5)
        a, b = 0.3, -0.7
        verts[:, 2] = a * verts[:, 0] + b * verts[:, 1]
        expected = torch.tensor([-a, -b, 1.0], dtype=torch.float64) / math.sqrt(a * a + b * b + 1)
        torch.testing.assert_close(face_normals(verts[None], faces)[0], expected.expand(faces.shape[0], 3))
        torch.testing.assert_close(vertex_normals(verts[None], faces)[0], expected.expand(verts.shape[0], 3))

    def test_degenerate_face_is_finite(self):
        verts = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1, 0]]], dtype=torch.float64, requires_grad=True)
        faces = torch.tensor([[0, 1, 2], [0, 0, 3], [0, 1, 3]])  # collinear, repeated vertex, fine
        n = face_normals(verts, faces)
        assert n[0, 0].abs().sum() == 0 and n[0, 1].abs().sum() == 0
        (n.sum() + vertex_normals(verts, faces).sum() + face_areas(verts, faces).sum()).backward()
        assert torch.isfinite(verts.grad).all()

    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_dtype(self, dtype, devices, noisy_grid):
        verts, faces, _ = noisy_grid
        for device in devices:
            v = verts.to(device=device, dtype=dtype)
            for out in (face_normals(v, faces), face_areas(v, faces), vertex_normals(v, faces)):
                assert out.dtype == dtype and out.device == v.device

    def test_batch(self, noisy_grid):
        verts, faces, _ = noisy_grid
        batch = torch.cat([verts, 2 * verts + 1])
        out = face_normals(batch, faces)
        assert out.shape == (2, faces.shape[0], 3)
        torch.testing.assert_close(out[0], out[1])  # scaling and translation keep unit normals

    def test_gradcheck(self, noisy_grid):
        verts, faces, _ = noisy_grid
        verts = verts.clone().requires_grad_(True)
        assert torch.autograd.gradcheck(lambda v: face_normals(v, faces), (verts,))
        assert torch.autograd.gradcheck(lambda v: face_normals(v, faces, normalize=False), (verts,))
        assert torch.autograd.gradcheck(lambda v: face_areas(v, faces), (verts,))

    def test_exception(self):
        faces = torch.tensor([[0, 1, 2]])
        with pytest.raises(ValueError, match=r"verts must have shape \(B, V, 3\), got \(5, 3\)"):
            face_normals(torch.zeros(5, 3), faces)
        with pytest.raises(ValueError, match=r"verts must have shape \(B, V, 3\), got \(1, 5, 2\)"):
            face_areas(torch.zeros(1, 5, 2), faces)
        with pytest.raises(TypeError, match="faces must be an integer tensor"):
            vertex_normals(torch.zeros(1, 5, 3), faces.float())
        with pytest.raises(ValueError, match="faces indexes vertex 2, but there are only 2 vertices"):
            face_normals(torch.zeros(1, 2, 3), faces)


class TestFaceAreas:
    def test_analytic(self, grid):
        tri = torch.tensor([[[0.0, 0, 0], [3, 0, 0], [0, 4, 0]]])
        torch.testing.assert_close(face_areas(tri, torch.tensor([[0, 1, 2]])), torch.tensor([[6.0]]))
        verts, faces, _ = grid(4, 5, 0.5)
        areas = face_areas(verts[None], faces)
        torch.testing.assert_close(areas, torch.full((1, faces.shape[0]), 0.125, dtype=torch.float64))
        torch.testing.assert_close(areas.sum(), torch.tensor(1.5 * 2.0, dtype=torch.float64))

    def test_against_reference(self, noisy_grid):
        verts, faces, _ = noisy_grid
        ref = [0.5 * math.sqrt(sum(x * x for x in n)) for n in _face_normals_reference(verts[0], faces)]
        torch.testing.assert_close(face_areas(verts, faces)[0], torch.tensor(ref, dtype=torch.float64))


class TestVertexNormals:
    def test_against_reference(self, noisy_grid):
        verts, faces, _ = noisy_grid
        ref = torch.tensor(_vertex_normals_reference(verts[0], faces), dtype=torch.float64)
        out = vertex_normals(verts, faces)
        assert out.shape == verts.shape
        torch.testing.assert_close(out[0], ref)

    def test_isolated_vertex(self):
        verts = torch.rand(1, 4, 3, dtype=torch.float64)
        out = vertex_normals(verts, torch.tensor([[0, 1, 2]]))
        assert (out[0, 3] == 0).all() and torch.isfinite(out).all()

    def test_gradcheck(self, noisy_grid):
        verts, faces, _ = noisy_grid
        verts = verts.clone().requires_grad_(True)
        assert torch.autograd.gradcheck(lambda v: vertex_normals(v, faces), (verts,))
