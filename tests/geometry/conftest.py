"""Small analytic meshes shared by the geometry tests (fixtures only; references live in the tests)."""

from __future__ import annotations

import pytest
import torch


def _grid(nx: int, ny: int, spacing: float = 1.0, *, uv_spacing: float | None = None, dtype=torch.float64):
    """Regular nx x ny grid in the z = 0 plane, two right triangles per quad, normals +z.

    Vertex (i, j) has index j * nx + i, position (i * spacing, j * spacing, 0) and UV
    (i, j) * uv_spacing (default: the spacing). Quad (a, b, c, d) counter-clockwise is split along
    b-d into [a, b, d] and [b, c, d].
    """
    uv_spacing = spacing if uv_spacing is None else uv_spacing
    j, i = torch.meshgrid(torch.arange(ny), torch.arange(nx), indexing="ij")
    i, j = i.reshape(-1).double(), j.reshape(-1).double()  # float64 before scaling, then cast
    verts = torch.stack([i * spacing, j * spacing, torch.zeros_like(i)], -1).to(dtype)
    uvs = torch.stack([i * uv_spacing, j * uv_spacing], -1).to(dtype)
    faces = []
    for jj in range(ny - 1):
        for ii in range(nx - 1):
            a = jj * nx + ii
            b, c, d = a + 1, a + nx + 1, a + nx
            faces += [[a, b, d], [b, c, d]]
    return verts, torch.tensor(faces, dtype=torch.long), uvs


def _random_rotation(generator: torch.Generator, dtype=torch.float64) -> torch.Tensor:
    q, r = torch.linalg.qr(torch.randn(3, 3, generator=generator, dtype=torch.float64))
    q = q * torch.sign(torch.diagonal(r))
    if torch.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q.to(dtype)


def _interior(nx: int, ny: int) -> torch.Tensor:
    j, i = torch.meshgrid(torch.arange(ny), torch.arange(nx), indexing="ij")
    keep = (i > 0) & (i < nx - 1) & (j > 0) & (j < ny - 1)
    return (j * nx + i)[keep]


def _cylinder(verts: torch.Tensor, radius: float) -> torch.Tensor:
    """Roll a flat grid (x = arc length) around the y axis: an exact isometry of the smooth sheet."""
    theta = verts[..., 0] / radius
    return torch.stack(
        [radius * torch.sin(theta), verts[..., 1], radius * (1 - torch.cos(theta))], dim=-1
    )


@pytest.fixture
def grid():
    return _grid


@pytest.fixture
def interior():
    return _interior


@pytest.fixture
def cylinder():
    return _cylinder


@pytest.fixture
def random_rotation():
    return _random_rotation


@pytest.fixture
def noisy_grid():
    """The 4 x 5 grid (spacing 1) with seeded random z noise, batched as (1, 20, 3), float64."""
    verts, faces, uvs = _grid(4, 5)
    g = torch.Generator().manual_seed(0)
    verts = verts.clone()
    verts[:, 2] = 0.3 * torch.randn(verts.shape[0], generator=g, dtype=torch.float64)
    verts[:, :2] += 0.1 * torch.randn(verts.shape[0], 2, generator=g, dtype=torch.float64)
    return verts.unsqueeze(0), faces, uvs


@pytest.fixture
def devices():
    out = [torch.device("cpu")]
    if torch.cuda.is_available():
        out.append(torch.device("cuda"))
    return out

