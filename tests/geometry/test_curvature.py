import math

import numpy as np
import pytest
import torch

from sft.geometry import rq_curvature


def _vertex_normals_reference(p, faces):
    acc = np.zeros_like(p)
    for f in faces.tolist():
        n = np.cross(p[f[1]] - p[f[0]], p[f[2]] - p[f[0]])  # = 2 * area * unit normal
        for i in f:
            acc[i] += n
    return acc / np.linalg.norm(acc, axis=1, keepdims=True)


def _rq_reference(verts, faces, include_center=True):
    """Loop per vertex: Sigma_i from the neighbourhood, RQ at each neighbourhood normal, min / max."""
    p = verts.numpy()
    normals = _vertex_normals_reference(p, faces)
    nbrs = [set() for _ in range(p.shape[0])]
    for f in faces.tolist():
        for a in f:
            nbrs[a].update(b for b in f if b != a)
    rq_min, rq_max = [], []
    for i, ring in enumerate(nbrs):
        hood = sorted(ring | {i}) if include_center else sorted(ring)
        q = p[hood]
        centred = q - q.mean(axis=0)
        sigma = centred.T @ centred / len(hood)  # eq. 4 with the 1/N_K normalisation
        rqs = [n @ sigma @ n / (n @ n) for n in normals[hood]]
        rq_min.append(min(rqs))
        rq_max.append(max(rqs))
    return torch.tensor(rq_min), torch.tensor(rq_max)


class TestRQCurvature:
    def test_smoke(self, noisy_grid):
        verts, faces, _ = noisy_grid
        out = rq_curvature(verts, faces)
        assert out.rq_min.shape == out.rq_max.shape == (1, 20)
        rq_min, rq_max = out  # unpacks like a tuple
        assert (rq_min >= 0).all() and (rq_max >= rq_min).all() and (rq_max > 0).any()

    @pytest.mark.parametrize("include_center", [True, False])
    def test_against_reference(self, noisy_grid, include_center):
        verts, faces, _ = noisy_grid
        rq_min, rq_max = rq_curvature(verts, faces, include_center=include_center)
        ref_min, ref_max = _rq_reference(verts[0], faces, include_center)
        torch.testing.assert_close(rq_min[0], ref_min)
        torch.testing.assert_close(rq_max[0], ref_max)

    def test_zero_on_rotated_plane(self, grid, random_rotation):
        verts, faces, _ = grid(5, 6, 0.3)
        gen = torch.Generator().manual_seed(7)
        verts = verts.clone()
        verts[:, :2] += 0.05 * torch.randn(verts.shape[0], 2, generator=gen, dtype=torch.float64)  # irregular
        for _ in range(3):
            moved = verts @ random_rotation(gen).T + torch.randn(3, generator=gen, dtype=torch.float64)
            rq_min, rq_max = rq_curvature(moved[None], faces)
            # in-plane variance is about 0.3^2 = 0.09; out of plane only rounding remains
            assert rq_max.abs().max() < 1e-26

    def test_rigid_invariance(self, noisy_grid, random_rotation):
        verts, faces, _ = noisy_grid
        rot = random_rotation(torch.Generator().manual_seed(2))
        moved = verts @ rot.T + torch.tensor([10.0, -3.0, 5.0], dtype=torch.float64)
        for a, b in zip(rq_curvature(moved, faces), rq_curvature(verts, faces)):
            torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-14)

    def test_scales_as_length_squared(self, noisy_grid):
        verts, faces, _ = noisy_grid
        for a, b in zip(rq_curvature(2.5 * verts, faces), rq_curvature(verts, faces)):
            torch.testing.assert_close(a, 6.25 * b)

    def test_cylinder_tighter_is_larger(self, grid, cylinder, interior):
        # RQ ~ h^4 / r^2 on a cylinder of radius r sampled at spacing h, zero on the plane
        verts, faces, _ = grid(9, 7, 0.1)
        inner = interior(9, 7)
        means = {}
        for radius in (1.0, 2.0, math.inf):
            bent = verts if radius == math.inf else cylinder(verts, radius)
            rq_min, rq_max = rq_curvature(bent[None], faces)
            means[radius] = (rq_min[0, inner].mean(), rq_max[0, inner].mean())
        for k in range(2):
            assert means[1.0][k] > means[2.0][k] > 0
            assert means[math.inf][k] < 1e-30
            # halving the radius multiplies RQ by about 4 (to the sampling's first order)
            assert 3.0 < means[1.0][k] / means[2.0][k] < 5.0

    def test_isolated_vertex(self):
        verts = torch.rand(1, 5, 3, dtype=torch.float64)
        rq_min, rq_max = rq_curvature(verts, torch.tensor([[0, 1, 2], [0, 2, 3]]), include_center=False)
        assert rq_min[0, 4] == 0 and rq_max[0, 4] == 0 and torch.isfinite(rq_min).all()

    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_dtype(self, dtype, devices, noisy_grid):
        verts, faces, _ = noisy_grid
        for device in devices:
            out = rq_curvature(verts.to(device=device, dtype=dtype), faces)
            assert all(t.dtype == dtype and t.device.type == device.type for t in out)

    def test_gradcheck(self, grid):
        verts, faces, _ = grid(3, 3)
        gen = torch.Generator().manual_seed(4)
        verts = (verts + 0.2 * torch.randn(verts.shape, generator=gen, dtype=torch.float64))[None]
        verts.requires_grad_(True)
        assert torch.autograd.gradcheck(lambda v: torch.cat(rq_curvature(v, faces), dim=1), (verts,))

    def test_exception(self):
        with pytest.raises(ValueError, match=r"verts must have shape \(B, V, 3\), got \(5, 3\)"):
            rq_curvature(torch.zeros(5, 3), torch.tensor([[0, 1, 2]]))
        with pytest.raises(ValueError, match=r"faces must have shape \(F, 3\)"):
            rq_curvature(torch.zeros(1, 5, 3), torch.tensor([[0, 1]]))
