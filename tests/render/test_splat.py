from __future__ import annotations

import pytest
import torch

import sft
from sft.examples._make import rolled_towel
from sft.render import render_template
from sft.render.splat import SplatSettings, face_samples, splat


def _compare(template, verts, camera):
    exact = render_template(template, camera, verts)
    soft = splat(verts[None], template.faces, camera, uvs=template.uvs, texture=template.texture_tensor())
    m = exact.mask[0, 0]
    sil = soft.silhouette[0, 0] > 0.5
    iou = float((m & sil).sum() / (m | sil).sum())
    both = m & sil
    depth = (soft.depth[0, 0] - exact.depth[0, 0]).abs()[both]
    cos = (soft.normals[0] * exact.normals[0]).sum(0)[both].clamp(-1, 1)
    return iou, depth, torch.rad2deg(torch.acos(cos)), exact, soft


def test_face_samples():
    for n in (1, 2, 3, 4):
        b = face_samples(n, dtype=torch.float64)
        assert b.shape == (n * n, 3)
        assert torch.allclose(b.sum(-1), torch.ones(n * n, dtype=torch.float64))
        assert (b > 0).all()
        assert torch.allclose(b.mean(0), torch.full((3,), 1 / 3, dtype=torch.float64))  # uniform: centroid
    with pytest.raises(ValueError, match="subdivision must be >= 1"):
        face_samples(0)


def test_matches_exact_renderer_on_a_plane(top_camera):
    t = sft.Template.grid(2.0, 3.0, 9, 13, texture_px_per_unit=32)
    verts = t.verts + torch.tensor([0.1, -0.2, 0.3])
    iou, depth, angle, exact, soft = _compare(t, verts, top_camera)
    assert iou > 0.97
    assert float(depth.max()) < 1e-4  # a plane: every splat lies on it
    assert float(angle.max()) < 1e-3
    from kornia.morphology import erosion

    inner = erosion(exact.mask.double(), torch.ones(3, 3, dtype=torch.float64))[0, 0] > 0.5
    weight = soft.weight[0, 0][inner]
    assert float(weight.mean()) == pytest.approx(1.0, abs=0.03)  # each splat hands out its pixel area
    assert float(weight.min()) > 0.7


def test_matches_exact_renderer_on_a_bent_sheet():
    t = sft.Template.grid(4.0, 6.0, 21, 31, texture_px_per_unit=32)
    verts = rolled_towel(t)
    camera = sft.Camera.look_at(eye=(0.8, -6.5, 8.0), target=(0.0, 0.3, 0.5), width=96, height=96, fov_deg=48.0)
    iou, depth, angle, exact, soft = _compare(t, verts, camera)
    span = float(exact.depth[exact.mask].max() - exact.depth[exact.mask].min())
    assert iou > 0.97
    assert float(depth.mean()) < 0.005 * span
    assert float(angle.median()) < 2.0
    rgb = (soft.rgb[0] - exact.rgb[0]).abs().mean(0)[exact.mask[0, 0] & (soft.silhouette[0, 0] > 0.5)]
    assert float(rgb.mean()) < 0.12  # blurred by the splats, but the same texture and shading


def test_gradients_reach_the_vertices(top_camera):
    t = sft.Template.grid(2.0, 3.0, 5, 7, texture_px_per_unit=16)
    v = (t.verts + torch.tensor([0.0, 0.0, 0.2]))[None].requires_grad_()
    out = splat(v, t.faces, top_camera, uvs=t.uvs, texture=t.texture_tensor())
    (out.depth.sum() + out.silhouette.sum() + out.rgb.sum()).backward()
    assert torch.isfinite(v.grad).all() and v.grad.abs().sum() > 0
    assert v.grad[0, :, 2].abs().sum() > 0  # depth pulls on z


def test_gradcheck():
    # Soft z's nearest depth is detached by design, so finite differences (which move it) disagree
    # with the analytic gradient there; a huge tau makes that term vanish and checks the rest.
    camera = sft.Camera.look_at(eye=(0.1, -0.2, 3.0), target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), width=10, height=10, fov_deg=40.0)
    camera = camera.to(dtype=torch.float64)
    t = sft.Template.grid(1.0, 1.0, 2, 2, texture_px_per_unit=8)
    verts = (t.verts.double() + 0.013)[None].requires_grad_()
    settings = SplatSettings(subdivision=2, tau=1e6)
    tex = t.texture_tensor(dtype=torch.float64)

    def fn(v):
        out = splat(v, t.faces, camera, uvs=t.uvs.double(), texture=tex, settings=settings)
        return out.depth, out.silhouette, out.rgb, out.normals

    assert torch.autograd.gradcheck(fn, (verts,), eps=1e-6, atol=1e-5)


def test_cardinality_and_dtype(top_camera):
    t = sft.Template.grid(2.0, 3.0, 5, 7, texture_px_per_unit=16)
    v = torch.stack([t.verts, t.verts + torch.tensor([0.0, 0.0, 0.5])]).double()
    out = splat(v, t.faces, top_camera)
    assert out.rgb.shape == (2, 3, 64, 64) and out.depth.dtype == torch.float64
    single = splat(v[1:], t.faces, top_camera)
    assert torch.allclose(out.depth[1:], single.depth)


def test_exception(top_camera):
    t = sft.Template.grid(2.0, 3.0, 5, 7, texture_px_per_unit=16)
    with pytest.raises(ValueError, match=r"verts must have shape \(B, V, 3\)"):
        splat(t.verts, t.faces, top_camera)
    with pytest.raises(ValueError, match="uvs and texture must be given together"):
        splat(t.verts[None], t.faces, top_camera, uvs=t.uvs)
    with pytest.raises(sft.InputError, match=r"splat.radius must lie in \(0.0, 1.5\], got 2.0"):
        SplatSettings(radius=2.0)
    with pytest.raises(sft.InputError, match=r"splat.subdivision must be an integer >= 1, got 0"):
        SplatSettings(subdivision=0)
    with pytest.raises(ValueError, match="need 1 or 1 cameras, got 2"):
        splat(t.verts[None], t.faces, sft.Camera.stack([top_camera, top_camera]))


def _plain_raster(pix, z, weight, colour, normals, h, w, sigma, radius, tau):
    """The splats' images written with plain tensor operations (autograd differentiates them): the
    slow, obvious reference for the renderer's hand-written backward pass."""
    b = z.shape[0]
    offsets = torch.tensor([(dx, dy) for dy in (-1, 0, 1) for dx in (-1, 0, 1)], dtype=z.dtype)
    target = pix.detach().round()[..., None, :] + offsets  # (B, N, 9, 2)
    d2 = ((target - pix[..., None, :]) ** 2).sum(-1)
    kern = torch.exp(-d2 / (2 * sigma**2)) * (1.0 - d2 / radius**2).clamp(min=0) ** 2
    kern = kern / kern.sum(-1, keepdim=True).clamp(min=1e-12)
    inside = (target[..., 0] >= 0) & (target[..., 0] <= w - 1) & (target[..., 1] >= 0) & (target[..., 1] <= h - 1)
    inside = inside & (z[..., None] > 1e-6)
    contrib = weight[..., None] * kern * inside
    flat = (target[..., 1].clamp(0, h - 1) * w + target[..., 0].clamp(0, w - 1)).long()
    idx = (flat + (torch.arange(b) * (h * w)).view(b, 1, 1)).reshape(-1)
    zc = z[..., None].expand_as(contrib).reshape(-1)
    big = torch.finfo(z.dtype).max
    zmin = torch.full((b * h * w,), big, dtype=z.dtype).scatter_reduce(
        0, idx, torch.where(inside.reshape(-1), zc.detach(), torch.full_like(zc, big)), reduce="amin")
    cw = contrib.reshape(-1) * torch.exp(-(zc - zmin[idx]).clamp(min=0) / tau)
    values = torch.cat([colour, z[..., None], normals, torch.ones_like(z[..., None])], dim=-1)
    values = values[..., None, :].expand(-1, -1, 9, -1).reshape(-1, 8)
    acc = torch.zeros(b * h * w, 8, dtype=z.dtype).index_add(0, idx, values * cw[:, None])
    coverage = torch.zeros(b * h * w, dtype=z.dtype).index_add(0, idx, contrib.reshape(-1))
    total = acc[:, 7]
    denom = total.clamp(min=1e-8)[:, None]
    nrm = acc[:, 4:7] / acc[:, 4:7].norm(dim=-1, keepdim=True).clamp(min=1e-8)
    has = (total > 1e-8)[:, None]

    def image(x):
        return (x * has).reshape(b, h, w, -1).permute(0, 3, 1, 2)

    return (image(acc[:, 0:3] / denom), image(acc[:, 3:4] / denom), image(nrm),
            coverage.clamp(0.0, 1.0).reshape(b, 1, h, w), coverage.reshape(b, 1, h, w))


def test_raster_matches_the_plain_formulas():
    # A folded sheet (two layers: the soft z matters) seen by two cameras as a batch of two, part
    # of it outside the image; values and float64 gradients against the plain formulas.
    from sft.render.shading import DEFAULT_AMBIENT, DEFAULT_LIGHT
    from sft.render.splat import _Raster, _samples

    t = sft.Template.grid(4.0, 6.0, 9, 13, texture_px_per_unit=8)
    verts = rolled_towel(t).double()
    cams = sft.Camera.stack([
        sft.Camera.look_at(eye=(0.8, -6.5, 8.0), target=(0.0, 0.3, 0.5), width=40, height=32, fov_deg=48.0),
        sft.Camera.look_at(eye=(2.0, 1.0, 5.0), target=(1.5, 1.0, 0.0), width=40, height=32, fov_deg=40.0),
    ]).to(dtype=torch.float64)
    samples = _samples(verts[None].expand(2, -1, -1), t.faces, cams, t.uvs.double(), t.texture_tensor(dtype=torch.float64),
                       SplatSettings(), DEFAULT_LIGHT, DEFAULT_AMBIENT)
    tensors = [x.detach().clone().requires_grad_() for x in samples]
    constants = (cams.height, cams.width, 0.6, 1.5, 0.1)
    gen = torch.Generator().manual_seed(0)
    fast = _Raster.apply(*tensors, *constants)
    weights = [torch.rand(x.shape, generator=gen, dtype=torch.float64) - 0.5 for x in fast]
    plain = _plain_raster(*tensors, *constants)
    drawn = plain[4].detach()
    assert float(drawn.amax()) > 0.5 and float((drawn == 0).double().mean()) > 0.05  # drawn, not everywhere
    for a, b in zip(fast, plain):
        assert a.shape == b.shape
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    grads_fast = torch.autograd.grad(sum((x * w).sum() for x, w in zip(fast, weights)), tensors)
    grads_plain = torch.autograd.grad(sum((x * w).sum() for x, w in zip(plain, weights)), tensors)
    for a, b in zip(grads_fast, grads_plain):
        assert float(b.abs().max()) > 0
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-10)


def test_albedo_once_renders_as_the_texture_lookup(top_camera):
    # The per-sample colours looked up once (as the refinement does) render exactly what the
    # lookup inside every render gives, with the same gradients; a batch shares them.
    from sft.render.splat import sample_albedo

    t = sft.Template.grid(2.0, 3.0, 5, 7, texture_px_per_unit=16)
    v = torch.stack([t.verts, t.verts + torch.tensor([0.1, 0.0, 0.3])]).double().requires_grad_()
    tex = t.texture_tensor(dtype=torch.float64)
    settings = SplatSettings(subdivision=2)
    cam = top_camera.to(dtype=torch.float64)
    looked_up = splat(v, t.faces, cam, uvs=t.uvs, texture=tex, settings=settings)
    albedo = sample_albedo(t.faces, t.uvs, tex, settings.subdivision)
    assert albedo.shape == (1, t.faces.shape[0] * 4, 3) and albedo.dtype == torch.float64
    once = splat(v, t.faces, cam, settings=settings, albedo=albedo)
    assert float(looked_up.rgb.std()) > 0.01  # textured, not flat
    for a, b in zip((looked_up.rgb, looked_up.depth, looked_up.normals), (once.rgb, once.depth, once.normals)):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    g1 = torch.autograd.grad(looked_up.rgb.sum(), v)[0]
    g2 = torch.autograd.grad(once.rgb.sum(), v)[0]
    torch.testing.assert_close(g1, g2, rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="give albedo or uvs and texture, not both"):
        splat(v, t.faces, cam, uvs=t.uvs, texture=tex, settings=settings, albedo=albedo)
    with pytest.raises(ValueError, match=r"albedo must have shape \(1, F S, 3\) = \(1, 432, 3\) for 48 faces at subdivision 3"):
        splat(v, t.faces, cam, albedo=albedo)
