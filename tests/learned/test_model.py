from __future__ import annotations

import math

import pytest
import torch

import sft
from sft.learned.losses import DeformLossWeights, deformnet_losses
from sft.learned.model import DeformNet, DeformNetConfig, fourier_features
from sft.geometry import face_normals, metric_tensor, rq_curvature


def _inputs(b=2, h=32, w=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, 3, h, w, generator=g), torch.rand(b, 1, h, w, generator=g) * 5, torch.rand(b, 3, h, w, generator=g)


def test_fourier_features_against_a_loop():
    uv = torch.rand(7, 2, dtype=torch.float64)
    f = fourier_features(uv, 3)
    assert f.shape == (7, 2 + 4 * 3)
    for i in range(7):
        expected = [uv[i, 0], uv[i, 1]]
        expected += [math.sin(2**k * math.pi * uv[i, c]) for k in range(3) for c in range(2)]
        expected += [math.cos(2**k * math.pi * uv[i, c]) for k in range(3) for c in range(2)]
        torch.testing.assert_close(f[i], torch.tensor(expected, dtype=torch.float64))


@pytest.mark.parametrize("encoder", ["small", "resnet18-half", "resnet18"])
def test_shapes_and_start_at_rest(encoder):
    t = sft.Template.grid(1.0, 1.4, 6, 8)
    net = DeformNet(DeformNetConfig(num_verts=t.num_verts, image_size=(32, 32), encoder=encoder, feature_dim=16, hidden_dim=32), t.uvs)
    out = net(*_inputs())
    assert out.shape == (2, t.num_verts, 3)
    assert torch.equal(out, torch.zeros_like(out))  # zero-initialised head: the rest template


def test_factored_first_layer_equals_the_concatenated_one():
    t = sft.Template.grid(1.0, 1.4, 6, 8)
    net = DeformNet(DeformNetConfig(num_verts=t.num_verts, image_size=(32, 32), modalities=("depth",)), t.uvs).eval()
    g = torch.randn(2, net.first_global.in_features)
    factored = net.first_global(g)[:, None] + net.first_local(net.uv_features)[None]
    w = torch.cat([net.first_global.weight, net.first_local.weight], 1)
    full = torch.cat([g[:, None].expand(-1, t.num_verts, -1), net.uv_features[None].expand(2, -1, -1)], -1) @ w.T + net.first_global.bias
    torch.testing.assert_close(factored, full, rtol=1e-5, atol=1e-5)


def test_deterministic_and_modalities():
    t = sft.Template.grid(1.0, 1.4, 6, 8)
    cfg = DeformNetConfig(num_verts=t.num_verts, image_size=(32, 32), modalities=("depth", "normals"))
    torch.manual_seed(0)
    a = DeformNet(cfg, t.uvs)
    torch.manual_seed(0)
    b = DeformNet(cfg, t.uvs)
    torch.nn.init.normal_(a.head.weight)
    b.head.weight.data.copy_(a.head.weight)
    x = _inputs()
    a.eval(), b.eval()
    torch.testing.assert_close(a(*x), b(*x), rtol=0, atol=0)
    # the RGB-free model ignores the colour image
    rgb2 = torch.rand_like(x[0])
    torch.testing.assert_close(a(*x), a(rgb2, x[1], x[2]), rtol=0, atol=0)


def test_bad_config_and_inputs():
    t = sft.Template.grid(1.0, 1.4, 6, 8)
    with pytest.raises(ValueError, match="encoder"):
        DeformNetConfig(num_verts=48, encoder="vit")
    with pytest.raises(ValueError, match="modalities"):
        DeformNetConfig(num_verts=48, modalities=("thermal",))
    with pytest.raises(ValueError, match="uvs"):
        DeformNet(DeformNetConfig(num_verts=50), t.uvs)
    net = DeformNet(DeformNetConfig(num_verts=t.num_verts, image_size=(32, 32)), t.uvs)
    with pytest.raises(ValueError, match="trained on"):
        net(*_inputs(h=64, w=64))


def _loop_losses(pred, truth, faces, uvs, rest):
    """Slow references of eqs. 1, 2, 5, 6, one element at a time."""
    b, v, _ = pred.shape
    disp = sum(float(((pred[i, j] - truth[i, j]) ** 2).sum()) for i in range(b) for j in range(v)) / (b * v)
    n1, n2 = face_normals(pred, faces), face_normals(truth, faces)
    normal = sum(float((1 - n1[i, f] @ n2[i, f]) ** 2) for i in range(b) for f in range(len(faces))) / (b * len(faces))
    c1, c2 = rq_curvature(pred, faces), rq_curvature(truth, faces)
    curv = sum(float((c1.rq_min[i, j] - c2.rq_min[i, j]) ** 2 + (c1.rq_max[i, j] - c2.rq_max[i, j]) ** 2)
               for i in range(b) for j in range(v)) / (b * v)
    g1, g0 = metric_tensor(pred, faces, uvs), metric_tensor(rest[None], faces, uvs)
    iso = sum(float(torch.sqrt(((g1[i, f] - g0[0, f]) ** 2).sum() / (g0[0, f] ** 2).sum()))
              for i in range(b) for f in range(len(faces))) / (b * len(faces))
    return disp, normal, curv, iso


def test_losses_against_a_loop_reference():
    t = sft.Template.grid(1.0, 1.4, 4, 5)
    rest = t.verts.double()
    g = torch.Generator().manual_seed(0)
    truth = rest[None].repeat(2, 1, 1) + 0.05 * torch.randn(2, t.num_verts, 3, generator=g, dtype=torch.float64)
    pred = truth + 0.05 * torch.randn(2, t.num_verts, 3, generator=g, dtype=torch.float64)
    out = deformnet_losses(pred, truth, t.faces, t.uvs.double(), rest)
    ref = _loop_losses(pred, truth, t.faces, t.uvs.double(), rest)
    for name, value in zip(("displacement", "normal", "curvature", "isometry"), ref):
        assert math.isclose(float(out[name]), value, rel_tol=1e-9, abs_tol=1e-15), name
    w = DeformLossWeights()
    expected = w.displacement * ref[0] + w.normal * ref[1] + w.curvature * ref[2] + w.isometry * ref[3]
    assert math.isclose(float(out["total"]), expected, rel_tol=1e-9)
    zero = deformnet_losses(truth, truth, t.faces, t.uvs.double(), rest)
    assert float(zero["displacement"]) == 0 and float(zero["normal"]) < 1e-20 and float(zero["curvature"]) == 0


def test_losses_gradcheck():
    t = sft.Template.grid(1.0, 1.4, 3, 4)
    rest = t.verts.double()
    g = torch.Generator().manual_seed(1)
    truth = rest[None] + 0.05 * torch.randn(1, t.num_verts, 3, generator=g, dtype=torch.float64)
    pred = (truth + 0.05 * torch.randn(1, t.num_verts, 3, generator=g, dtype=torch.float64)).requires_grad_()
    assert torch.autograd.gradcheck(lambda p: deformnet_losses(p, truth, t.faces, t.uvs.double(), rest)["total"], (pred,))


def test_losses_bad_shapes():
    t = sft.Template.grid(1.0, 1.4, 3, 4)
    with pytest.raises(ValueError, match="pred and truth"):
        deformnet_losses(t.verts[None], t.verts, t.faces, t.uvs, t.verts)
