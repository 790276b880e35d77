import math

import numpy as np
import pytest
import torch

from sft.geometry import (
    cotangent_laplacian,
    laplacian_smoothing,
    mesh_edges,
    neighbor_distance,
    uniform_laplacian,
)


def _angle(p, c, a, b):
    """Angle at corner c of triangle (c, a, b), from acos, as a pen-and-paper check would do it."""
    u = [p[a][k] - p[c][k] for k in range(3)]
    v = [p[b][k] - p[c][k] for k in range(3)]
    dot = sum(x * y for x, y in zip(u, v))
    return math.acos(dot / math.sqrt(sum(x * x for x in u) * sum(y * y for y in v)))


def _cot_weights_reference(verts, faces):
    """Dict {(i, j): w_ij} with w_ij = sum over the faces containing edge ij of cot(opposite angle) / 2."""
    p = verts.tolist()
    w = {}
    for f in faces.tolist():
        for k in range(3):
            c, a, b = f[k], f[(k + 1) % 3], f[(k + 2) % 3]
            key = (min(a, b), max(a, b))
            w[key] = w.get(key, 0.0) + 0.5 / math.tan(_angle(p, c, a, b))
    return w


def _dense_reference(weights, num_verts, normalize):
    lap = [[0.0] * num_verts for _ in range(num_verts)]
    for (i, j), w in weights.items():
        lap[i][j] -= w
        lap[j][i] -= w
        lap[i][i] += w
        lap[j][j] += w
    if normalize:
        for i in range(num_verts):
            d = lap[i][i]
            lap[i] = [x / d if d != 0 else 0.0 for x in lap[i]]
    return torch.tensor(lap, dtype=torch.float64)


def _smoothing_reference(verts, faces, method):
    """Loop over vertices: mean over vertices of || p_i - sum_j w_ij p_j / sum_j w_ij ||."""
    p = verts.tolist()
    if method == "uniform":
        weights = {tuple(e): 1.0 for e in mesh_edges(faces).tolist()}
    else:
        weights = _cot_weights_reference(verts, faces)
    num = [[0.0, 0.0, 0.0] for _ in p]
    den = [0.0 for _ in p]
    for (i, j), w in weights.items():
        for a, b in ((i, j), (j, i)):
            num[a] = [num[a][k] + w * p[b][k] for k in range(3)]
            den[a] += w
    norms = [math.dist(p[i], [x / den[i] for x in num[i]]) for i in range(len(p)) if den[i] != 0]
    return sum(norms) / len(norms)


def _neighbor_distance_reference(verts, faces):
    p = verts.tolist()
    nbrs = [set() for _ in p]
    for a, b in mesh_edges(faces).tolist():
        nbrs[a].add(b)
        nbrs[b].add(a)
    per = [sum(math.dist(p[i], p[j]) for j in s) / len(s) for i, s in enumerate(nbrs) if s]
    return sum(per) / len(per)


class TestUniformLaplacian:
    @pytest.mark.parametrize("normalize", [True, False])
    def test_against_reference(self, grid, normalize):
        _, faces, _ = grid(4, 5)
        edges = mesh_edges(faces)
        lap = uniform_laplacian(21, edges, normalize=normalize, dtype=torch.float64)
        assert lap.is_sparse and lap.shape == (21, 21) and lap.dtype == torch.float64
        ref = _dense_reference({tuple(e): 1.0 for e in edges.tolist()}, 21, normalize)
        torch.testing.assert_close(lap.to_dense(), ref)

    def test_rows(self, grid):
        _, faces, _ = grid(4, 5)
        lap = uniform_laplacian(20, mesh_edges(faces)).to_dense()
        assert lap.dtype == torch.get_default_dtype()
        torch.testing.assert_close(lap.sum(dim=1), torch.zeros(20))  # constants are in the kernel
        torch.testing.assert_close(torch.diagonal(lap), torch.ones(20))

    def test_exception(self):
        with pytest.raises(ValueError, match=r"edges must have shape \(E, 2\), got \(3,\)"):
            uniform_laplacian(3, torch.tensor([0, 1, 2]))
        with pytest.raises(ValueError, match="edges indexes vertex 3"):
            uniform_laplacian(3, torch.tensor([[0, 3]]))
        with pytest.raises(TypeError, match="dtype must be a floating point torch.dtype"):
            uniform_laplacian(3, torch.tensor([[0, 1]]), dtype=torch.long)


class TestCotangentLaplacian:
    @pytest.mark.parametrize("normalize", [True, False])
    def test_against_reference(self, noisy_grid, normalize):
        verts, faces, _ = noisy_grid
        ref = _dense_reference(_cot_weights_reference(verts[0], faces), 20, normalize)
        torch.testing.assert_close(cotangent_laplacian(verts[0], faces, normalize=normalize).to_dense(), ref)
        batched = cotangent_laplacian(torch.cat([verts, verts]), faces, normalize=normalize)
        assert batched.shape == (2, 20, 20)
        torch.testing.assert_close(batched.to_dense()[1], ref)

    def test_right_triangle_grid(self, grid):
        # Unit grid split along one diagonal: every triangle has angles 90, 45, 45 degrees. An interior
        # axis-aligned edge sees two 45-degree angles, w = (1 + 1) / 2 = 1; a boundary one sees one,
        # w = 1 / 2; a diagonal sees two right angles, w = 0. Interior rows are the 5-point stencil.
        verts, faces, _ = grid(4, 5)
        lap = cotangent_laplacian(verts, faces).to_dense()
        for a, b in mesh_edges(faces).tolist():
            pa, pb = verts[a], verts[b]
            if (pa[0] != pb[0]) and (pa[1] != pb[1]):
                expected = 0.0
            elif (pa[0] == pb[0] and pa[0] in (0, 3)) or (pa[1] == pb[1] and pa[1] in (0, 4)):
                expected = -0.5
            else:
                expected = -1.0
            assert lap[a, b].item() == pytest.approx(expected, abs=1e-12)
        assert lap[5, 5].item() == pytest.approx(4.0)  # interior vertex (1, 1)
        assert lap[0, 0].item() == pytest.approx(1.0)  # corner with its diagonal: 0.5 + 0.5

    def test_linear_precision(self, grid, interior):
        # On a flat, irregular triangulation the cotangent Laplacian of a linear function vanishes at
        # interior vertices (the uniform one does not).
        verts, faces, _ = grid(6, 6, 0.5)
        gen = torch.Generator().manual_seed(11)
        verts = verts.clone()
        verts[:, :2] += 0.1 * torch.randn(verts.shape[0], 2, generator=gen, dtype=torch.float64)
        f = 0.7 * verts[:, 0] - 1.3 * verts[:, 1] + 2.0
        inner = interior(6, 6)
        cot = cotangent_laplacian(verts, faces)
        torch.testing.assert_close((cot @ f[:, None])[inner, 0], torch.zeros(len(inner), dtype=torch.float64))
        lp = cot @ verts
        torch.testing.assert_close(lp[inner], torch.zeros(len(inner), 3, dtype=torch.float64))
        uni = uniform_laplacian(36, mesh_edges(faces), dtype=torch.float64)
        assert (uni @ f[:, None])[inner].abs().max() > 1e-3

    def test_degenerate_is_finite(self):
        verts = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1, 0]]], dtype=torch.float64, requires_grad=True)
        faces = torch.tensor([[0, 1, 2], [0, 1, 3], [1, 1, 3]])
        lap = cotangent_laplacian(verts, faces).to_dense()
        assert torch.isfinite(lap).all() and lap.abs().max() < 1e7
        loss = laplacian_smoothing(verts, faces, method="cot")
        loss.sum().backward()
        assert torch.isfinite(loss).all() and torch.isfinite(verts.grad).all()

    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_dtype(self, dtype, devices, noisy_grid):
        verts, faces, _ = noisy_grid
        for device in devices:
            lap = cotangent_laplacian(verts.to(device=device, dtype=dtype)[0], faces)
            assert lap.dtype == dtype and lap.device.type == device.type

    def test_exception(self):
        faces = torch.tensor([[0, 1, 2]])
        with pytest.raises(ValueError, match=r"verts must have shape \(V, 3\) or \(B, V, 3\), got \(3, 2\)"):
            cotangent_laplacian(torch.zeros(3, 2), faces)
        with pytest.raises(TypeError, match="verts must be a floating point tensor"):
            cotangent_laplacian(torch.zeros(3, 3, dtype=torch.long), faces)


class TestLaplacianSmoothing:
    @pytest.mark.parametrize("method", ["uniform", "cot"])
    def test_against_reference(self, noisy_grid, method):
        verts, faces, _ = noisy_grid
        out = laplacian_smoothing(torch.cat([verts, 0.5 * verts]), faces, method=method)
        assert out.shape == (2,)
        ref = _smoothing_reference(verts[0], faces, method)
        assert out[0].item() == pytest.approx(ref, rel=1e-12)
        assert out[1].item() == pytest.approx(0.5 * ref, rel=1e-12)

    def test_flat_regular_grid_interior(self, grid):
        # only boundary vertices are off their neighbours' mean on a flat regular grid
        verts, faces, _ = grid(4, 4)
        assert laplacian_smoothing(verts[None], faces, method="cot").item() > 0
        bumped = verts.clone()
        bumped[5, 2] = 1.0
        assert laplacian_smoothing(bumped[None], faces).item() > laplacian_smoothing(verts[None], faces).item()

    @pytest.mark.parametrize("method", ["uniform", "cot"])
    def test_gradcheck(self, noisy_grid, method):
        verts, faces, _ = noisy_grid
        verts = verts.clone().requires_grad_(True)
        assert torch.autograd.gradcheck(lambda v: laplacian_smoothing(v, faces, method=method), (verts,))

    def test_detach_weights(self, noisy_grid):
        verts, faces, _ = noisy_grid
        v1 = verts.clone().requires_grad_(True)
        v2 = verts.clone().requires_grad_(True)
        laplacian_smoothing(v1, faces, method="cot").sum().backward()
        laplacian_smoothing(v2, faces, method="cot", detach_weights=True).sum().backward()
        assert torch.isfinite(v2.grad).all() and not torch.allclose(v1.grad, v2.grad)

    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_dtype(self, dtype, devices, noisy_grid):
        verts, faces, _ = noisy_grid
        for device in devices:
            v = verts.to(device=device, dtype=dtype)
            for out in (laplacian_smoothing(v, faces, method="cot"), neighbor_distance(v, faces)):
                assert out.dtype == dtype and out.device.type == device.type

    def test_exception(self, noisy_grid):
        verts, faces, _ = noisy_grid
        with pytest.raises(ValueError, match=r"method must be one of .* got 'cotan'"):
            laplacian_smoothing(verts, faces, method="cotan")
        with pytest.raises(ValueError, match=r"verts must have shape \(B, V, 3\), got \(20, 3\)"):
            laplacian_smoothing(verts[0], faces)


class TestNeighborDistance:
    def test_against_reference(self, noisy_grid):
        verts, faces, _ = noisy_grid
        out = neighbor_distance(verts, faces)
        assert out.shape == (1,)
        assert out.item() == pytest.approx(_neighbor_distance_reference(verts[0], faces), rel=1e-12)

    def test_analytic(self, grid):
        # 2 x 2 grid, one diagonal (1-2): corners 0 and 3 see two unit edges, 1 and 2 see two unit
        # edges and the diagonal: mean of (1, 1, (2 + sqrt 2) / 3, (2 + sqrt 2) / 3)
        verts, faces, _ = grid(2, 2)
        expected = (2 + 2 * (2 + math.sqrt(2)) / 3) / 4
        assert neighbor_distance(verts[None], faces).item() == pytest.approx(expected)

    def test_gradcheck(self, noisy_grid):
        verts, faces, _ = noisy_grid
        verts = verts.clone().requires_grad_(True)
        assert torch.autograd.gradcheck(lambda v: neighbor_distance(v, faces), (verts,))

    def test_exception(self):
        with pytest.raises(TypeError, match="verts must be a torch.Tensor, got ndarray"):
            neighbor_distance(np.zeros((1, 3, 3)), torch.tensor([[0, 1, 2]]))


def test_smoothing_with_given_edges_matches_and_checks_them():
    import sft
    from sft.geometry import mesh_edges

    t = sft.Template.grid(1.0, 1.5, 4, 5, texture_px_per_unit=4)
    verts = (t.verts + 0.05 * torch.randn(t.verts.shape, generator=torch.Generator().manual_seed(0)))[None]
    torch.testing.assert_close(laplacian_smoothing(verts, t.faces, edges=mesh_edges(t.faces)), laplacian_smoothing(verts, t.faces))
    with pytest.raises(ValueError, match="edges"):
        laplacian_smoothing(verts, t.faces, edges=torch.tensor([[0, 99]]))
