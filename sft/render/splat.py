r"""A differentiable splat renderer (kornia projection, torch scatter), for shape refinement.

Each face carries ``S`` fixed barycentric samples (the centroids of its subdivision into
``n^2`` small triangles, ``S = n^2``). A sample at camera-frame position :math:`X = R p + t` is
projected with kornia's ``project_points`` and splatted onto the pixels of a 3 x 3 window around it
with a tapered Gaussian

.. math:: k(d) = e^{-d^2 / 2\sigma^2} \, \max(0, 1 - d^2 / r^2)^2, \qquad r = 1.5 \text{ px},

normalised over the window, so that every sample hands out exactly its weight
:math:`w = A_{px} / S`, the face's projected area (pixels) shared by its samples. A pixel covered
by one surface thus gathers a total weight of about 1: the silhouette is ``clamp(sum w, 0, 1)``.
The taper goes smoothly to zero at the window's edge; a hard cut-off there breaks the gradients.

Occlusion is soft: each contribution is scaled by :math:`e^{-(z - z_{min}) / \tau}` where
:math:`z_{min}` is the pixel's nearest contribution (detached), so the front surface dominates and
the back of a fold fades out within :math:`\tau` (template units). Colour, depth and normals are
the weighted means of the contributions; colour is the texture at the sample's UV shaded by
:func:`sft.render.shading.lambert` (the exact renderer's model), normals are the face normals in the
camera frame turned towards the camera. Everything is differentiable with respect to the vertices
(and the texture).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from kornia.geometry.camera.perspective import project_points

from sft.camera import Camera
from sft.render.shading import DEFAULT_AMBIENT, DEFAULT_LIGHT, lambert
from sft.settings import Settings, check_int, check_positive, check_range
from sft.texture import sample_texture

__all__ = ["SplatOutput", "SplatSettings", "splat", "face_samples"]


@dataclass(frozen=True)
class SplatSettings(Settings):
    """Attributes: ``subdivision`` n (n^2 samples per face), ``sigma`` (px), ``radius`` (px, the
    taper's zero; at most 1.5 for the 3 x 3 window), ``tau`` (soft-z depth scale, template units)."""

    subdivision: int = 3
    sigma: float = 0.6
    radius: float = 1.5
    tau: float = 0.1

    def _check(self) -> None:
        check_int("splat.subdivision", self.subdivision, minimum=1)
        check_positive("splat.sigma", self.sigma)
        check_range("splat.radius", self.radius, 0.0, 1.5, lo_open=True)
        check_positive("splat.tau", self.tau)


@dataclass(frozen=True)
class SplatOutput:
    """Images of B renders, channels first: ``rgb`` (B, 3, H, W), ``depth`` (B, 1, H, W),
    ``normals`` (B, 3, H, W), ``silhouette`` (B, 1, H, W) in [0, 1] and ``weight`` (B, 1, H, W), the
    raw summed splat weight. Colour, depth and normals are 0 where the weight is 0."""

    rgb: torch.Tensor
    depth: torch.Tensor
    normals: torch.Tensor
    silhouette: torch.Tensor
    weight: torch.Tensor


def face_samples(subdivision: int, *, dtype=torch.float32, device=None) -> torch.Tensor:
    """(S, 3) barycentric coordinates: centroids of the n^2 sub-triangles of a face, S = n^2."""
    n = int(subdivision)
    if n < 1:
        raise ValueError(f"subdivision must be >= 1, got {subdivision}")
    out = []
    for i in range(n):
        for j in range(n - i):
            # upward sub-triangle (i, j), (i + 1, j), (i, j + 1)
            out.append(((i + 1 / 3) / n, (j + 1 / 3) / n))
            if i + j < n - 1:  # downward sub-triangle (i + 1, j), (i, j + 1), (i + 1, j + 1)
                out.append(((i + 2 / 3) / n, (j + 2 / 3) / n))
    ab = torch.tensor(out, dtype=dtype, device=device)
    return torch.cat([1.0 - ab.sum(-1, keepdim=True), ab], dim=-1)


def splat(
    verts: torch.Tensor,
    faces: torch.Tensor,
    camera: Camera,
    *,
    uvs: torch.Tensor | None = None,
    texture: torch.Tensor | None = None,
    settings: SplatSettings = SplatSettings(),
    light=DEFAULT_LIGHT,
    ambient: float = DEFAULT_AMBIENT,
) -> SplatOutput:
    """Render meshes differentiably.

    Args:
        verts: (B, V, 3) world positions (gradients flow to them).
        faces: (F, 3) int64.
        camera: B cameras or one for all.
        uvs: (V, 2) and texture (3, Ht, Wt) in [0, 1]: with both, RGB is the shaded texture;
            without, a uniform 0.8 grey albedo.
        settings: :class:`SplatSettings`.

    Returns:
        :class:`SplatOutput` in the dtype and on the device of ``verts``.
    """
    if verts.ndim != 3 or verts.shape[-1] != 3:
        raise ValueError(f"verts must have shape (B, V, 3), got {tuple(verts.shape)}")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must have shape (F, 3), got {tuple(faces.shape)}")
    if (uvs is None) != (texture is None):
        raise ValueError("uvs and texture must be given together")
    b = verts.shape[0]
    if len(camera) not in (1, b):
        raise ValueError(f"need 1 or {b} cameras, got {len(camera)}")
    dtype, device = verts.dtype, verts.device
    h, w = camera.height, camera.width
    faces = faces.to(device)
    cam = camera.to(device=device, dtype=dtype)
    k = cam.intrinsics.expand(b, 3, 3)
    w2c = cam.world_to_camera.expand(b, 4, 4)

    bary = face_samples(settings.subdivision, dtype=dtype, device=device)  # (S, 3)
    s = bary.shape[0]
    tri = verts[:, faces]  # (B, F, 3, 3) world
    tri_c = tri @ w2c[:, None, :3, :3].transpose(-1, -2) + w2c[:, None, None, :3, 3]  # camera frame
    pts = torch.einsum("sk,bfkc->bfsc", bary, tri_c)  # (B, F, S, 3)
    z = pts[..., 2]
    # Projection through kornia; samples behind the camera are dropped below.
    pix = project_points(pts.reshape(b, -1, 3), k[:, None]).reshape(b, -1, s, 2)
    tri_px = project_points(tri_c.reshape(b, -1, 3), k[:, None]).reshape(b, -1, 3, 2)
    e1, e2 = tri_px[:, :, 1] - tri_px[:, :, 0], tri_px[:, :, 2] - tri_px[:, :, 0]
    area = 0.5 * (e1[..., 0] * e2[..., 1] - e1[..., 1] * e2[..., 0]).abs()  # (B, F) pixels
    weight = (area / s)[..., None].expand(-1, -1, s)  # (B, F, S)

    # Camera-frame face normals, turned to face the camera (double-sided cloth).
    n = torch.linalg.cross(tri_c[:, :, 1] - tri_c[:, :, 0], tri_c[:, :, 2] - tri_c[:, :, 0])
    n = n / n.norm(dim=-1, keepdim=True).clamp(min=1e-12)
    centre = tri_c.mean(2)
    n = torch.where(((n * centre).sum(-1, keepdim=True) > 0), -n, n)  # (B, F, 3)
    normals = n[:, :, None].expand(-1, -1, s, -1)
    if texture is not None:
        uv = torch.einsum("sk,fkc->fsc", bary, uvs.to(device=device, dtype=dtype)[faces]).reshape(1, -1, 2)
        albedo = sample_texture(texture.to(device=device, dtype=dtype), uv.expand(b, -1, -1)).reshape(b, -1, s, 3)
    else:
        albedo = torch.full_like(pts, 0.8)
    colour = lambert(albedo, normals, light=light, ambient=ambient)

    # 3 x 3 window around each sample's nearest pixel centre.
    base = pix.detach().round()
    offsets = torch.tensor([(dx, dy) for dy in (-1, 0, 1) for dx in (-1, 0, 1)], dtype=dtype, device=device)
    target = base[..., None, :] + offsets  # (B, F, S, 9, 2)
    d2 = ((target - pix[..., None, :]) ** 2).sum(-1)
    r2 = settings.radius**2
    kern = torch.exp(-d2 / (2 * settings.sigma**2)) * (1.0 - d2 / r2).clamp(min=0) ** 2
    kern = kern / kern.sum(-1, keepdim=True).clamp(min=1e-12)
    inside = (target[..., 0] >= 0) & (target[..., 0] <= w - 1) & (target[..., 1] >= 0) & (target[..., 1] <= h - 1)
    inside = inside & (z[..., None] > 1e-6)
    contrib = weight[..., None] * kern * inside  # (B, F, S, 9)
    flat_idx = (target[..., 1].clamp(0, h - 1) * w + target[..., 0].clamp(0, w - 1)).long()  # (B, F, S, 9)
    batch_off = (torch.arange(b, device=device) * (h * w)).view(b, 1, 1, 1)
    idx = (flat_idx + batch_off).reshape(-1)

    # Soft z: contributions behind the pixel's nearest one fade within tau.
    zc = z[..., None].expand_as(contrib).reshape(-1)
    big = torch.finfo(dtype).max
    zmin = torch.full((b * h * w,), big, dtype=dtype, device=device)
    zmin = zmin.scatter_reduce(0, idx, torch.where(inside.reshape(-1), zc.detach(), torch.full_like(zc, big)), reduce="amin")
    fade = torch.exp(-(zc - zmin[idx]).clamp(min=0) / settings.tau)
    cw = contrib.reshape(-1) * fade

    # One scatter for every channel: colour (3), depth (1), normals (3) and the weight itself (1).
    values = torch.cat([colour, z[..., None], normals, torch.ones_like(z[..., None])], dim=-1)  # (B, F, S, 8)
    values = values[..., None, :].expand(-1, -1, -1, 9, -1).reshape(-1, 8)
    acc = torch.zeros(b * h * w, 8, dtype=dtype, device=device).index_add(0, idx, values * cw[:, None])
    total = acc[:, 7]
    coverage = torch.zeros(b * h * w, dtype=dtype, device=device).index_add(0, idx, contrib.reshape(-1))
    denom = total.clamp(min=1e-8)[:, None]
    rgb = acc[:, 0:3] / denom
    depth = acc[:, 3:4] / denom
    nrm = acc[:, 4:7]
    nrm = nrm / nrm.norm(dim=-1, keepdim=True).clamp(min=1e-8)
    has = (total > 1e-8)[:, None]

    def image(x: torch.Tensor) -> torch.Tensor:
        return (x * has).reshape(b, h, w, -1).permute(0, 3, 1, 2).contiguous()

    return SplatOutput(
        rgb=image(rgb), depth=image(depth), normals=image(nrm),
        silhouette=coverage.clamp(0.0, 1.0).reshape(b, 1, h, w), weight=coverage.reshape(b, 1, h, w),
    )
