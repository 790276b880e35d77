import math

import pytest
import torch

from sft.geometry import edge_lengths, mesh_edges, vertex_neighbors


def _edges_reference(faces):
    out = set()
    for f in faces.tolist():
        for a, b in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0])):
            out.add((min(a, b), max(a, b)))
    return sorted(out)


def _neighbors_reference(faces, num_verts):
    nbrs = [set() for _ in range(num_verts)]
    for a, b in _edges_reference(faces):
        nbrs[a].add(b)
        nbrs[b].add(a)
    return [sorted(s) for s in nbrs]


class TestMeshEdges:
    def test_smoke(self):
        edges = mesh_edges(torch.tensor([[0, 1, 2], [2, 1, 3]]))
        assert edges.tolist() == [[0, 1], [0, 2], [1, 2], [1, 3], [2, 3]]
        assert edges.dtype == torch.long

    def test_against_reference(self, grid):
        _, faces, _ = grid(4, 5)
        perm = torch.randperm(faces.shape[0], generator=torch.Generator().manual_seed(1))
        edges = mesh_edges(faces[perm][:, [2, 0, 1]])  # order and rotation of faces do not matter
        assert edges.tolist() == [list(e) for e in _edges_reference(faces)]
        # Euler's formula for a disc: V - E + F = 1
        assert 20 - edges.shape[0] + faces.shape[0] == 1

    def test_int32_and_empty(self):
        assert mesh_edges(torch.tensor([[0, 1, 2]], dtype=torch.int32)).dtype == torch.long
        assert mesh_edges(torch.zeros((0, 3), dtype=torch.long)).shape == (0, 2)

    def test_exception(self):
        with pytest.raises(ValueError, match=r"faces must have shape \(F, 3\), got \(4,\)"):
            mesh_edges(torch.tensor([0, 1, 2, 3]))
        with pytest.raises(TypeError, match=r"faces must be an integer tensor .* got torch.float32"):
            mesh_edges(torch.zeros((2, 3)))
        with pytest.raises(TypeError, match="faces must be a torch.Tensor, got list"):
            mesh_edges([[0, 1, 2]])
        with pytest.raises(ValueError, match="non-negative"):
            mesh_edges(torch.tensor([[0, -1, 2]]))


class TestVertexNeighbors:
    def test_against_reference(self, grid):
        _, faces, _ = grid(4, 5)
        idx, mask = vertex_neighbors(faces, 21)  # vertex 20 is isolated
        ref = _neighbors_reference(faces, 21)
        assert idx.shape == mask.shape == (21, max(len(r) for r in ref)) == (21, 6)
        for i in range(21):
            assert idx[i][mask[i]].tolist() == ref[i]
            assert (idx[i][~mask[i]] == i).all()  # padding points at the vertex itself
        assert not mask[20].any()

    def test_exception(self):
        faces = torch.tensor([[0, 1, 2]])
        with pytest.raises(ValueError, match=r"faces indexes vertex 2, but there are only 2 vertices"):
            vertex_neighbors(faces, 2)
        with pytest.raises(TypeError, match="num_verts must be an int"):
            vertex_neighbors(faces, 3.0)
        with pytest.raises(ValueError, match="num_verts must be >= 0"):
            vertex_neighbors(faces, -1)


class TestEdgeLengths:
    def test_against_reference(self, noisy_grid):
        verts, faces, _ = noisy_grid
        edges = mesh_edges(faces)
        out = edge_lengths(verts, edges)
        ref = [math.dist(verts[0, a].tolist(), verts[0, b].tolist()) for a, b in edges.tolist()]
        assert out.shape == (1, edges.shape[0])
        torch.testing.assert_close(out[0], torch.tensor(ref, dtype=torch.float64))

    def test_isometric_bend(self, grid, cylinder):
        # rolling the grid keeps edges along y, and shortens edges along x to the chord length
        verts, faces, _ = grid(6, 3, 0.1)
        edges = mesh_edges(faces)
        flat = edge_lengths(verts[None], edges)
        bent = edge_lengths(cylinder(verts, 1.0)[None], edges)
        along_y = (verts[edges[:, 0], 0] == verts[edges[:, 1], 0])
        torch.testing.assert_close(bent[0, along_y], flat[0, along_y])
        along_x = (verts[edges[:, 0], 1] == verts[edges[:, 1], 1])
        chord = 2 * math.sin(0.05)
        torch.testing.assert_close(bent[0, along_x], torch.full_like(bent[0, along_x], chord))

    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_dtype(self, dtype, devices):
        for device in devices:
            verts = torch.rand(2, 3, 3, dtype=dtype, device=device)
            out = edge_lengths(verts, torch.tensor([[0, 1], [1, 2]]))
            assert out.dtype == dtype and out.device == verts.device and out.shape == (2, 2)

    def test_zero_length_gradient(self):
        verts = torch.zeros(1, 2, 3, dtype=torch.float64, requires_grad=True)
        out = edge_lengths(verts, torch.tensor([[0, 1]]))
        out.sum().backward()
        assert out.item() == 0 and torch.isfinite(verts.grad).all()

    def test_gradcheck(self, noisy_grid):
        verts, faces, _ = noisy_grid
        verts = verts.clone().requires_grad_(True)
        assert torch.autograd.gradcheck(lambda v: edge_lengths(v, mesh_edges(faces)), (verts,))

    def test_exception(self):
        with pytest.raises(ValueError, match=r"verts must have shape \(B, V, 3\), got \(5, 3\)"):
            edge_lengths(torch.zeros(5, 3), torch.tensor([[0, 1]]))
        with pytest.raises(TypeError, match="verts must be a floating point tensor, got torch.int64"):
            edge_lengths(torch.zeros(1, 5, 3, dtype=torch.long), torch.tensor([[0, 1]]))
        with pytest.raises(ValueError, match=r"edges must have shape \(E, 2\), got \(1, 3\)"):
            edge_lengths(torch.zeros(1, 5, 3), torch.tensor([[0, 1, 2]]))
        with pytest.raises(ValueError, match="edges indexes vertex 7"):
            edge_lengths(torch.zeros(1, 5, 3), torch.tensor([[0, 7]]))


def test_edge_stretch_of_a_uniform_scaling():
    from sft import Template
    from sft.geometry import edge_stretch

    t = Template.grid(2.0, 3.0, 5, 7)
    mean, most = edge_stretch(t.verts * 1.1, t.edges, t.rest_edge_lengths)
    assert mean == pytest.approx(0.1, abs=1e-6) and most == pytest.approx(0.1, abs=1e-6)
    # the rest lengths are float32: the rest shape stretches by their rounding only
    assert edge_stretch(t.verts, t.edges, t.rest_edge_lengths) == pytest.approx((0.0, 0.0), abs=1e-6)
