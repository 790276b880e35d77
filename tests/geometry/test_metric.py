import math

import numpy as np
import pytest
import torch

from sft.geometry import metric_tensor


def _metric_reference(verts, faces, uvs):
    """G = J^T J with J solved per face by numpy: [p1 - p0, p2 - p0] = J [u1 - u0, u2 - u0]."""
    p, u = verts.numpy(), uvs.numpy()
    out = []
    for f in faces.tolist():
        e = np.stack([p[f[1]] - p[f[0]], p[f[2]] - p[f[0]]], axis=1)  # 3 x 2
        d = np.stack([u[f[1]] - u[f[0]], u[f[2]] - u[f[0]]], axis=1)  # 2 x 2
        j = np.linalg.solve(d.T, e.T).T  # J d = e  <=>  d^T J^T = e^T
        out.append(j.T @ j)
    return torch.from_numpy(np.stack(out))


class TestMetricTensor:
    def test_smoke(self):
        verts = torch.tensor([[[0.0, 0, 0], [2, 0, 0], [0, 3, 0]]])
        uvs = torch.tensor([[0.0, 0], [1, 0], [0, 1]])
        out = metric_tensor(verts, torch.tensor([[0, 1, 2]]), uvs)
        torch.testing.assert_close(out, torch.tensor([[[[4.0, 0], [0, 9]]]]))

    def test_against_reference(self, noisy_grid):
        verts, faces, uvs = noisy_grid
        uvs = uvs + 0.05 * torch.randn(uvs.shape, generator=torch.Generator().manual_seed(3), dtype=uvs.dtype)
        out = metric_tensor(verts, faces, uvs)
        assert out.shape == (1, faces.shape[0], 2, 2)
        torch.testing.assert_close(out[0], _metric_reference(verts[0], faces, uvs))
        torch.testing.assert_close(out, out.transpose(-1, -2), rtol=0, atol=0)

    def test_flat_grid(self, grid):
        # x = (s / du) u on every face, so J = (s / du) [I; 0] and G = (s / du)^2 I
        s, du = 0.2, 0.05
        verts, faces, uvs = grid(4, 5, s, uv_spacing=du)
        out = metric_tensor(verts[None], faces, uvs)
        expected = (s / du) ** 2 * torch.eye(2, dtype=torch.float64)
        torch.testing.assert_close(out[0], expected.expand(faces.shape[0], 2, 2))

    def test_rigid_motion(self, noisy_grid, random_rotation):
        verts, faces, uvs = noisy_grid
        rot = random_rotation(torch.Generator().manual_seed(5))
        moved = verts @ rot.T + torch.tensor([1.0, -2.0, 3.0], dtype=torch.float64)
        torch.testing.assert_close(metric_tensor(moved, faces, uvs), metric_tensor(verts, faces, uvs))

    def test_cylinder_chord_consistent(self, grid, cylinder):
        # A cylinder sampled at angular step dtheta has planar triangles whose x-edges are chords of
        # length c = 2 R sin(dtheta / 2), at right angles to the y-edges (the chord lies in the xz
        # plane). A flat template with x-spacing c has congruent triangles, so G is equal exactly.
        radius, dtheta, s = 1.0, 0.1, 0.1
        c = 2 * radius * math.sin(dtheta / 2)
        nx, ny = 12, 4
        flat, faces, uvs = grid(nx, ny, s)
        flat = flat.clone()
        flat[:, 0] *= c / s  # x spacing c
        arc = flat.clone()
        arc[:, 0] *= radius * dtheta / c  # x = arc length i * R * dtheta
        bent = cylinder(arc, radius)
        g_flat = metric_tensor(flat[None], faces, uvs)
        g_bent = metric_tensor(bent[None], faces, uvs)
        torch.testing.assert_close(g_bent, g_flat, rtol=1e-12, atol=1e-12)

    def test_cylinder_arc_length(self, grid, cylinder):
        # Rolling a flat grid of spacing s keeps arc length, so each x-edge becomes a chord of length
        # 2 R sin(s / 2R) ~ s (1 - s^2 / (24 R^2)): G_xx shrinks by the chord factor
        # (2R/s sin(s/2R))^2 ~ 1 - s^2 / (12 R^2) = 1 - 8.3e-4 for s = 0.1, R = 1; G_yy and G_xy stay.
        radius, s = 1.0, 0.1
        flat, faces, uvs = grid(16, 4, s)
        g_flat = metric_tensor(flat[None], faces, uvs)
        g_bent = metric_tensor(cylinder(flat, radius)[None], faces, uvs)
        rel = (g_bent - g_flat).abs().amax() / g_flat.abs().amax()
        assert rel < 1e-3
        chord_factor = (2 * radius / s * math.sin(s / (2 * radius))) ** 2
        torch.testing.assert_close(g_bent[..., 0, 0], chord_factor * g_flat[..., 0, 0], rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(g_bent[..., 1:, :], g_flat[..., 1:, :], rtol=1e-12, atol=1e-12)

    def test_stretch_changes_metric(self, noisy_grid):
        verts, faces, uvs = noisy_grid
        stretched = verts * torch.tensor([1.1, 1.0, 1.0], dtype=torch.float64)
        g0 = metric_tensor(verts, faces, uvs)
        g1 = metric_tensor(stretched, faces, uvs)
        assert (g1 - g0).abs().amax() > 0.05 * g0.abs().amax()
        # a uniform 10% stretch scales G by 1.21
        torch.testing.assert_close(metric_tensor(1.1 * verts, faces, uvs), 1.21 * g0)

    def test_batched_uvs(self, noisy_grid):
        verts, faces, uvs = noisy_grid
        batch = torch.cat([verts, verts])
        g = metric_tensor(batch, faces, torch.stack([uvs, 2 * uvs]))
        torch.testing.assert_close(g[1], g[0] / 4)

    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_dtype(self, dtype, devices, noisy_grid):
        verts, faces, uvs = noisy_grid
        for device in devices:
            out = metric_tensor(verts.to(device=device, dtype=dtype), faces, uvs.float())
            assert out.dtype == dtype and out.device.type == device.type

    def test_gradcheck(self, noisy_grid):
        verts, faces, uvs = noisy_grid
        verts = verts.clone().requires_grad_(True)
        assert torch.autograd.gradcheck(lambda v: metric_tensor(v, faces, uvs), (verts,))

    def test_exception(self, noisy_grid):
        verts, faces, uvs = noisy_grid
        bad = uvs.clone()
        bad[5] = bad[4]  # face [4, 5, 8] collapses in UV
        with pytest.raises(ValueError, match="degenerate"):
            metric_tensor(verts, faces, bad)
        collinear = uvs.clone()
        collinear[:, 1] = 0.0
        with pytest.raises(ValueError, match=r"uvs give 24 degenerate"):
            metric_tensor(verts, faces, collinear)
        with pytest.raises(ValueError, match=r"uvs must have shape \(V, 2\) or \(B, V, 2\) with V=20"):
            metric_tensor(verts, faces, uvs[:10])
        with pytest.raises(TypeError, match="uvs must be a floating point tensor"):
            metric_tensor(verts, faces, uvs.long())
        with pytest.raises(ValueError, match=r"verts must have shape \(B, V, 3\), got \(20, 3\)"):
            metric_tensor(verts[0], faces, uvs)
