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
(and the texture). The splatting itself (kernel, soft z, accumulation) is one autograd node with a
hand-written backward pass, checked against the same formulas written plainly in the tests.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from kornia.geometry.camera.perspective import project_points

from sft.camera import Camera
from sft.render.shading import DEFAULT_AMBIENT, DEFAULT_LIGHT, lambert
from sft.settings import Settings, check_int, check_positive, check_range
from sft.texture import sample_texture

__all__ = ["SplatOutput", "SplatSettings", "splat", "face_samples", "sample_albedo"]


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
    albedo: torch.Tensor | None = None,
) -> SplatOutput:
    """Render meshes differentiably.

    Args:
        verts: (B, V, 3) world positions (gradients flow to them).
        faces: (F, 3) int64.
        camera: B cameras or one for all.
        uvs: (V, 2) and texture (3, Ht, Wt) in [0, 1]: with both, RGB is the shaded texture;
            without, a uniform 0.8 grey albedo.
        settings: :class:`SplatSettings`.
        albedo: (1, F S, 3) the samples' texture colours, :func:`sample_albedo` of the same faces,
            UVs, texture and subdivision, in place of ``uvs`` and ``texture``: a loop that renders
            one mesh many times looks the texture up once.

    Returns:
        :class:`SplatOutput` in the dtype and on the device of ``verts``.

    Raises:
        ValueError: shapes that do not fit, ``uvs`` without ``texture`` (or the reverse), or
            ``albedo`` together with them.
    """
    if verts.ndim != 3 or verts.shape[-1] != 3:
        raise ValueError(f"verts must have shape (B, V, 3), got {tuple(verts.shape)}")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must have shape (F, 3), got {tuple(faces.shape)}")
    if (uvs is None) != (texture is None):
        raise ValueError("uvs and texture must be given together")
    if albedo is not None and texture is not None:
        raise ValueError("give albedo or uvs and texture, not both")
    if albedo is not None and tuple(albedo.shape) != (1, faces.shape[0] * settings.subdivision**2, 3):
        raise ValueError(f"albedo must have shape (1, F S, 3) = (1, {faces.shape[0] * settings.subdivision**2}, 3) "
                         f"for {faces.shape[0]} faces at subdivision {settings.subdivision}, got {tuple(albedo.shape)}")
    b = verts.shape[0]
    if len(camera) not in (1, b):
        raise ValueError(f"need 1 or {b} cameras, got {len(camera)}")
    rgb, depth, nrm, silhouette, coverage = _Raster.apply(*_samples(verts, faces, camera, uvs, texture, settings, light, ambient, albedo),
                                                          camera.height, camera.width, settings.sigma, settings.radius,
                                                          settings.tau)
    return SplatOutput(rgb=rgb, depth=depth, normals=nrm, silhouette=silhouette, weight=coverage)


def sample_albedo(faces: torch.Tensor, uvs: torch.Tensor, texture: torch.Tensor, subdivision: int) -> torch.Tensor:
    """(1, F S, 3) the texture's colour at each splat sample of :func:`splat` (face by face, ``S =
    subdivision^2`` samples each), in the texture's dtype and on its device; differentiable with
    respect to the texture.

    Args:
        faces: (F, 3) int64. uvs: (V, 2). texture: (3, Ht, Wt) in [0, 1].
    """
    device, dtype = texture.device, texture.dtype
    bary = face_samples(subdivision, dtype=dtype, device=device)
    uv = torch.einsum("sk,fkc->fsc", bary, uvs.to(device=device, dtype=dtype)[faces.to(device)]).reshape(1, -1, 2)
    return sample_texture(texture, uv)


def _samples(verts, faces, camera, uvs, texture, settings, light, ambient, albedo=None) -> tuple[torch.Tensor, ...]:
    """The splat samples of :func:`splat`'s (checked) arguments, flattened over faces and samples:
    pixel positions (B, N, 2), camera depth (B, N), weight (B, N), shaded colour (B, N, 3) and
    camera-facing normals (B, N, 3), N = F S."""
    b = verts.shape[0]
    dtype, device = verts.dtype, verts.device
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
    # Colour: the texture at each sample's UV, shaded with its face's normal.
    if albedo is not None:
        albedo = albedo.to(device=device, dtype=dtype).reshape(1, -1, s, 3).expand(b, -1, -1, -1)
    elif texture is not None:
        albedo = sample_albedo(faces, uvs, texture.to(device=device, dtype=dtype), settings.subdivision)
        albedo = albedo.reshape(1, -1, s, 3).expand(b, -1, -1, -1)
    else:
        albedo = torch.full_like(pts, 0.8)
    colour = lambert(albedo, n[:, :, None].expand_as(albedo), light=light, ambient=ambient)
    # A view of its own: sharing the colour's would sum the gradients in another float order.
    normals = n[:, :, None].expand(-1, -1, s, -1)

    return pix.reshape(b, -1, 2), z.reshape(b, -1), weight.reshape(b, -1), colour.reshape(b, -1, 3), normals.reshape(b, -1, 3)


# The 3 x 3 window around a sample's nearest pixel centre, (dx, dy) row by row.
_WINDOW = tuple((dx, dy) for dy in (-1, 0, 1) for dx in (-1, 0, 1))


class _Raster(torch.autograd.Function):
    r"""The splats' images from their samples, with a hand-written backward pass.

    One node in the autograd graph in place of the sixty-odd of the same formulas written with
    tensor operations: it keeps what the backward pass needs and nothing else, and never builds the
    (contributions x channels) products twice. ``tests/render/test_splat.py`` checks it against the
    formulas written plainly (values and float64 gradients).

    Forward inputs, N samples per batch element: ``pix`` (B, N, 2) projected positions (pixels),
    ``z`` (B, N) camera depth, ``weight`` (B, N) the pixel area each sample hands out, ``colour``
    (B, N, 3), ``normals`` (B, N, 3); then the image size and the settings' sigma, radius and tau.
    Outputs: rgb (B, 3, H, W), depth (B, 1, H, W), normals (B, 3, H, W), silhouette and the summed
    weight (B, 1, H, W).

    Per sample i and window pixel k, with :math:`\delta = t_k - p_i` and :math:`d^2 = |\delta|^2`:
    :math:`g = e^{-d^2/2\sigma^2} q^2`, :math:`q = \max(0, 1 - d^2/r^2)`, :math:`\hat k = g / \sum_k g`,
    contribution :math:`c = w_i \hat k [\text{inside}]`, fade :math:`f = e^{-\max(0, z_i - z_{min})/\tau}`,
    :math:`A_p = \sum c f v_i` over the channels :math:`v = (\text{colour}, z, n, 1)`, coverage
    :math:`\sum c`. The outputs are :math:`A / A_7` (the normals renormalised) where :math:`A_7 > 10^{-8}`.
    """

    @staticmethod
    def forward(ctx, pix, z, weight, colour, normals, height: int, width: int, sigma: float, radius: float, tau: float):
        b, n = z.shape
        dtype, device = z.dtype, z.device
        p = height * width
        ox = torch.tensor([o[0] for o in _WINDOW], dtype=dtype, device=device)
        oy = torch.tensor([o[1] for o in _WINDOW], dtype=dtype, device=device)
        px, py = pix[..., 0], pix[..., 1]
        tx = px.round()[..., None] + ox  # (B, N, 9): the window's pixel centres
        ty = py.round()[..., None] + oy
        dx, dy = tx - px[..., None], ty - py[..., None]
        d2 = dx * dx + dy * dy
        e = torch.exp(-d2 / (2 * sigma**2))
        q = (1.0 - d2 / radius**2).clamp(min=0)
        g = e * q * q
        total_g = g.sum(-1, keepdim=True).clamp(min=1e-12)
        khat = g / total_g
        inside = (tx >= 0) & (tx <= width - 1) & (ty >= 0) & (ty <= height - 1) & (z[..., None] > 1e-6)
        insidef = inside.to(dtype)
        contrib = weight[..., None] * khat * insidef
        flat = ty.clamp(0, height - 1) * width + tx.clamp(0, width - 1)
        idx = (flat.long() + (torch.arange(b, device=device) * p).view(b, 1, 1)).reshape(-1)  # (B N 9)

        # Soft z against each pixel's nearest contribution (a constant of the pass: not differentiated).
        zc = z[..., None].expand(-1, -1, 9).reshape(-1)
        big = torch.finfo(dtype).max
        zmin = torch.full((b * p,), big, dtype=dtype, device=device)
        zmin = zmin.scatter_reduce(0, idx, torch.where(inside.reshape(-1), zc, torch.full_like(zc, big)), reduce="amin")
        dz = zc - zmin[idx]
        fade = torch.exp(-dz.clamp(min=0) / tau).view(b, n, 9)
        cw = contrib * fade

        # Channels first: colour (3), depth (1), normals (3), the weight itself (1).
        values = torch.cat([colour, z[..., None], normals, torch.ones_like(z[..., None])], dim=-1)  # (B, N, 8)
        vt = values.permute(2, 0, 1).reshape(8, b * n)
        acc = torch.zeros(8, b * p, dtype=dtype, device=device)
        products = torch.empty(8, b * n, 9, dtype=dtype, device=device)
        torch.mul(vt[:, :, None], cw.reshape(1, b * n, 9), out=products)
        acc.index_add_(1, idx, products.view(8, -1))
        coverage = torch.zeros(b * p, dtype=dtype, device=device).index_add_(0, idx, contrib.reshape(-1))
        total = acc[7]
        has = total > 1e-8
        denom = total.clamp(min=1e-8)
        hasf = has.to(dtype)
        rgb = acc[0:3] / denom * hasf
        depth = acc[3:4] / denom * hasf
        u = acc[4:7]
        norm = (u * u).sum(0).sqrt()
        m = norm.clamp(min=1e-8)
        nrm = u / m * hasf

        ctx.save_for_backward(dx, dy, e, q, total_g, khat, insidef, contrib, fade, (dz >= 0).view(b, n, 9), cw, idx,
                              values.reshape(b * n, 8), weight, acc, norm, coverage)
        ctx.constants = (b, n, height, width, sigma, radius, tau)

        def image(x: torch.Tensor) -> torch.Tensor:  # (C, B P) -> (B, C, H, W)
            return x.reshape(-1, b, height, width).transpose(0, 1).contiguous()

        return (image(rgb), image(depth), image(nrm), image(coverage.clamp(0.0, 1.0)[None]), image(coverage[None]))

    @staticmethod
    def backward(ctx, g_rgb, g_depth, g_nrm, g_sil, g_weight):
        dx, dy, e, q, total_g, khat, insidef, contrib, fade, front, cw, idx, values, weight, acc, norm, coverage = ctx.saved_tensors
        b, n, height, width, sigma, radius, tau = ctx.constants
        total = acc[7]
        denom, hasf, m = total.clamp(min=1e-8), (total > 1e-8).to(acc.dtype), norm.clamp(min=1e-8)

        def flat(x: torch.Tensor) -> torch.Tensor:  # (B, C, H, W) -> (C, B P)
            return x.transpose(0, 1).reshape(x.shape[1], -1)

        g_rgb, g_depth, g_nrm = flat(g_rgb), flat(g_depth), flat(g_nrm)
        # Through the images to the accumulated channels A and the coverage.
        g_acc = torch.empty_like(acc)
        scale = hasf / denom
        g_acc[0:3] = g_rgb * scale
        g_acc[3:4] = g_depth * scale
        g_total = -((g_rgb * acc[0:3]).sum(0) + g_depth[0] * acc[3]) * scale / denom
        g_acc[7] = g_total
        u = acc[4:7]
        gu = (g_nrm * u).sum(0)
        radial = torch.where(norm >= 1e-8, gu / (m * m * norm.clamp(min=1e-8)), torch.zeros_like(gu))
        g_acc[4:7] = hasf * (g_nrm / m - u * radial)
        sil_live = ((coverage >= 0) & (coverage <= 1)).to(coverage.dtype)
        g_cov = flat(g_sil)[0] * sil_live + flat(g_weight)[0]

        # Through the scatter to the samples' channels and the contributions.
        # Pixels' channels last, so that each contribution gathers one contiguous row of 8; the
        # window and channel sums as batched (1 x 9)(9 x 8) and (9 x 8)(8 x 1) products.
        picked = g_acc.t().contiguous().index_select(0, idx).view(b * n, 9, 8)
        g_values = torch.bmm(cw.reshape(b * n, 1, 9), picked).view(b * n, 8)
        g_cw = torch.bmm(picked, values.view(b * n, 8, 1)).view(b, n, 9)
        g_contrib = g_cw * fade + g_cov[idx].view(b, n, 9)
        g_fade = g_cw * contrib
        g_z = g_values[:, 3].view(b, n) - (g_fade * fade * front.to(fade.dtype)).sum(-1) / tau

        # Through the contribution c = w khat inside to the weight and the kernel.
        g_weight_in = (g_contrib * khat * insidef).sum(-1)
        g_khat = g_contrib * weight[..., None] * insidef
        g_g = (g_khat - (g_khat * khat).sum(-1, keepdim=True)) / total_g
        g_d2 = -g_g * e * q * (q / (2 * sigma**2) + 2.0 / radius**2)
        g_pix = torch.stack([(g_d2 * dx).sum(-1), (g_d2 * dy).sum(-1)], dim=-1) * -2.0

        g_colour = g_values[:, 0:3].reshape(b, n, 3)
        g_normals = g_values[:, 4:7].reshape(b, n, 3)
        return g_pix, g_z, g_weight_in, g_colour, g_normals, None, None, None, None, None
