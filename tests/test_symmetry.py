"""Template symmetries, the symmetric vertex error and the symmetric displacement loss."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import sft
from sft.errors import InputError
from sft.eval.bench import headline_metric
from sft.eval.metrics import evaluate, symmetric_vertex_errors
from sft.learned.losses import DeformLossWeights, deformnet_losses, symmetric_truth, symmetric_vertex_loss
from sft.texture import make_texture

# The documented table of Template.symmetries: (x, y) -> A (x, y), and the UV map it induces.
MAPS = [
    (((1, 0), (0, 1)), lambda u, v: (u, v)),
    (((-1, 0), (0, -1)), lambda u, v: (1 - u, 1 - v)),
    (((-1, 0), (0, 1)), lambda u, v: (1 - u, v)),
    (((1, 0), (0, -1)), lambda u, v: (u, 1 - v)),
    (((0, -1), (1, 0)), lambda u, v: (1 - v, u)),
    (((0, 1), (-1, 0)), lambda u, v: (v, 1 - u)),
    (((0, 1), (1, 0)), lambda u, v: (v, u)),
    (((0, -1), (-1, 0)), lambda u, v: (1 - v, 1 - u)),
]


def _with_stripes(template: sft.Template, *, left=False, right=False, top=False, bottom=False) -> sft.Template:
    """The plain texture with a red band (a tenth of the side) along the chosen image borders."""
    h, w = template.texture.shape[:2]
    image = make_texture("plain", width=w, height=h)
    bw, bh = max(1, w // 10), max(1, h // 10)
    red = np.array([220, 30, 30], np.uint8)
    if left:
        image[:, :bw] = red
    if right:
        image[:, w - bw:] = red
    if top:
        image[:bh] = red
    if bottom:
        image[h - bh:] = red
    return template.with_texture(image)


def _brute_relabelling(template: sft.Template, matrix) -> list[int] | None:
    """For each vertex, the vertex at its image under ``matrix`` about the centre (a plain loop)."""
    verts = template.verts.double().tolist()
    centre = [sum(v[k] for v in verts) / len(verts) for k in range(3)]
    out = []
    for x, y, _ in verts:
        lx, ly = x - centre[0], y - centre[1]
        target = (matrix[0][0] * lx + matrix[0][1] * ly + centre[0], matrix[1][0] * lx + matrix[1][1] * ly + centre[1])
        dists = [math.hypot(v[0] - target[0], v[1] - target[1]) for v in verts]
        j = min(range(len(verts)), key=dists.__getitem__)
        if dists[j] > 1e-5:
            return None
        out.append(j)
    return out


class TestTemplateSymmetries:
    @pytest.mark.parametrize("args, texture, count", [
        ((2.0, 2.0, 5, 5), "plain", 8),
        ((2.0, 3.0, 5, 7), "plain", 4),
        ((2.0, 2.0, 5, 6), "plain", 4),  # a square sheet whose vertices are not a square lattice
        ((4.0, 6.0, 21, 31), "textured", 1),
        ((2.0, 2.0, 5, 5), "textured", 1),
    ])
    def test_cardinality(self, args, texture, count):
        t = sft.Template.grid(*args, texture=texture, texture_px_per_unit=32)
        sym = t.symmetries()
        assert sym.dtype == torch.int64 and sym.shape == (count, t.num_verts)
        assert torch.equal(sym[0], torch.arange(t.num_verts))
        assert t.symmetries() is sym  # computed once

    def test_default_template(self):
        t = sft.Template.grid()
        assert t.symmetries().shape == (1, 651) and not t.is_plain
        assert t.with_texture("plain").symmetries().shape == (4, 651) and t.with_texture("plain").is_plain

    @pytest.mark.parametrize("stripes, kept", [
        (dict(left=True), [0, 3]),  # only the mirror that keeps the left side left
        (dict(top=True), [0, 2]),
        (dict(left=True, right=True), [0, 1, 2, 3]),
        (dict(left=True, right=True, top=True, bottom=True), list(range(8))),
        # left and top (u = 0 and v = 1) bands meet at a corner, symmetric about the diagonal through it
        (dict(left=True, top=True), [0, 7]),
    ])
    def test_texture_breaks_symmetries(self, stripes, kept):
        plain = sft.Template.grid(2.0, 2.0, 5, 5, texture="plain", texture_px_per_unit=64)
        t = _with_stripes(plain, **stripes)
        assert not t.is_plain
        expected = plain.symmetries()[kept]
        assert torch.equal(t.symmetries(), expected)

    @pytest.mark.parametrize("args", [(2.0, 2.0, 4, 4), (2.0, 3.0, 4, 6)])
    def test_rows_follow_the_documented_maps(self, args):
        t = sft.Template.grid(*args, texture="plain")
        sym = t.symmetries()
        xy, uv = t.verts[:, :2].double(), t.uvs.double()
        for s, p in enumerate(sym):
            assert torch.equal(torch.sort(p).values, torch.arange(t.num_verts))  # a permutation
            matrix, uv_map = MAPS[s]
            a = torch.tensor(matrix, dtype=torch.float64)
            assert torch.allclose(xy[p], xy @ a.T, atol=1e-6)  # vertex i goes to the image of its position
            assert torch.allclose(t.verts[p, 2], t.verts[:, 2])
            u, v = uv_map(uv[:, 0], uv[:, 1])
            assert torch.allclose(uv[p], torch.stack([u, v], 1), atol=1e-6)

    @pytest.mark.parametrize("args", [(1.0, 1.0, 4, 4), (1.0, 1.5, 3, 5)])
    def test_against_brute_force(self, args):
        t = sft.Template.grid(*args, texture="plain")
        expected = [row for row in (_brute_relabelling(t, m) for m, _ in MAPS) if row is not None]
        assert t.symmetries().tolist() == expected

    def test_against_symmetric_relabelings(self):
        from sft.classical.folds import symmetric_relabelings

        t = sft.Template.grid(2.0, 3.0, 5, 7, texture="plain")
        shape = t.verts + 0.1 * torch.randn(t.verts.shape, generator=torch.Generator().manual_seed(0))
        theirs = symmetric_relabelings(shape, t)
        ours = [shape[p] for p in t.symmetries()[1:]]
        assert len(theirs) == len(ours) == 3
        assert all(torch.equal(a, b) for a, b in zip(theirs, ours))

    def test_tilted_sheet(self):
        # a rigidly moved plain square keeps its symmetries: they are of its own plane
        t = sft.Template.grid(2.0, 2.0, 4, 4, texture="plain")
        angle = 0.7
        rot = torch.tensor([[1.0, 0, 0], [0, math.cos(angle), -math.sin(angle)], [0, math.sin(angle), math.cos(angle)]])
        moved = t.with_verts(t.verts @ rot.T + torch.tensor([0.3, -1.0, 2.0]))
        assert torch.equal(moved.symmetries(), t.symmetries())

    def test_not_flat_or_not_a_grid(self):
        t = sft.Template.grid(2.0, 2.0, 5, 5, texture="plain")
        bent = t.verts.clone()
        bent[:, 2] = 0.3 * bent[:, 0] ** 2
        assert torch.equal(t.with_verts(bent).symmetries(), torch.arange(25)[None])
        loose = sft.Template(t.verts, t.faces, t.uvs, t.texture, grid_shape=None)
        assert torch.equal(loose.symmetries(), torch.arange(25)[None])
        # a sheet stretched on one side is no longer mirror- or turn-symmetric
        skew = t.verts.clone()
        skew[:, 0] += 0.2 * (skew[:, 1] > 0.5)
        assert t.with_verts(skew).symmetries().shape[0] < 8

    def test_saved_and_loaded(self, tmp_path):
        t = sft.Template.grid(2.0, 2.0, 5, 5, texture="plain", texture_px_per_unit=16)
        back = sft.Template.load(t.save(tmp_path / "square.obj"))
        assert torch.equal(back.symmetries(), t.symmetries())
        textured = sft.Template.grid(2.0, 2.0, 5, 5, texture_px_per_unit=16)
        assert sft.Template.load(textured.save(tmp_path / "textured.obj")).symmetries().shape == (1, 25)


class TestLoadPlain:
    def test_obj_without_material_is_plain(self, tmp_path):
        lines = [f"v {x - 1} {y - 1} 0" for y in range(3) for x in range(3)]
        lines += [f"vt {x / 2} {y / 2}" for y in range(3) for x in range(3)]
        for j in range(2):
            for i in range(2):
                a = j * 3 + i + 1
                lines += [f"f {a}/{a} {a + 1}/{a + 1} {a + 4}/{a + 4}", f"f {a}/{a} {a + 4}/{a + 4} {a + 3}/{a + 3}"]
        (tmp_path / "bare.obj").write_text("\n".join(lines) + "\n")
        t = sft.Template.load(tmp_path / "bare.obj")
        assert t.is_plain and t.grid_shape == (3, 3)
        assert t.symmetries().shape == (8, 9)
        assert not sft.Template.load(tmp_path / "bare.obj", texture="textured").is_plain


class TestSymmetricVertexErrors:
    def test_against_brute_force(self):
        g = torch.Generator().manual_seed(3)
        t = sft.Template.grid(1.0, 1.0, 4, 4, texture="plain")
        perms = torch.cat([t.symmetries(), torch.stack([torch.randperm(16, generator=g) for _ in range(4)])])
        for trial in range(5):
            est = torch.randn(16, 3, generator=g, dtype=torch.float64)
            truth = torch.randn(16, 3, generator=g, dtype=torch.float64)
            if trial == 0:
                truth[perms[5]] = est + 0.01  # truth[p_5] is near the estimate: that row must win
            errors, index = symmetric_vertex_errors(est, truth, perms)
            means = []
            for p in perms.tolist():
                means.append(sum(math.dist(est[i].tolist(), truth[p[i]].tolist()) for i in range(16)) / 16)
            best = min(range(len(means)), key=means.__getitem__)
            assert index == best
            expected = [math.dist(est[i].tolist(), truth[perms[best, i]].tolist()) for i in range(16)]
            assert errors.tolist() == pytest.approx(expected, rel=1e-12)
            assert float(errors.mean()) == pytest.approx(min(means), rel=1e-12)
            if trial == 0:
                assert index == 5

    def test_ties_take_the_first(self):
        est = torch.zeros(4, 3)
        truth = torch.zeros(4, 3)
        sym = torch.tensor([[0, 1, 2, 3], [3, 2, 1, 0]])
        assert symmetric_vertex_errors(est, truth, sym)[1] == 0

    def test_exception(self):
        est = torch.zeros(4, 3)
        with pytest.raises(InputError, match=r"symmetries must be an \(S, 4\) int64 tensor with S >= 1, got \(\(1, 3\)"):
            symmetric_vertex_errors(est, est, torch.zeros(1, 3, dtype=torch.int64))
        with pytest.raises(InputError, match=r"index vertices in \[0, 4\), got values in \[0, 4\]"):
            symmetric_vertex_errors(est, est, torch.tensor([[0, 1, 2, 4]]))
        with pytest.raises(InputError, match=r"share a shape \(V, 3\), got \(4, 3\) and \(5, 3\)"):
            symmetric_vertex_errors(est, torch.zeros(5, 3), torch.arange(4)[None])


class TestEvaluate:
    def test_plain_relabelled_truth(self):
        t = sft.Template.grid(1.0, 1.4, 6, 8, texture="plain", texture_px_per_unit=32)
        g = torch.Generator().manual_seed(0)
        truth = t.verts + 0.05 * torch.randn(t.verts.shape, generator=g)
        truth[:, 2] += 0.2 * t.verts[:, 0]  # tilted, so the relabellings differ
        half_turn = t.symmetries()[1]
        out = evaluate(truth[half_turn], truth, t, hausdorff=False)
        assert out["symmetric_vertex_error"] == pytest.approx(0.0, abs=1e-7) and out["symmetry_index"] == 1
        assert out["mean_vertex_error"] > 0.1
        assert out["symmetric_vertex_error_fraction"] == pytest.approx(out["symmetric_vertex_error"] / t.shorter_side)
        noisy = truth + 0.1 * torch.randn(truth.shape, generator=g)
        out = evaluate(noisy, truth, t, hausdorff=False)
        assert out["symmetric_vertex_error"] <= out["mean_vertex_error"]

    def test_textured_is_raw(self):
        t = sft.Template.grid(1.0, 1.4, 6, 8, texture_px_per_unit=32)
        assert t.symmetries().shape[0] == 1
        truth = t.verts + 0.05 * torch.randn(t.verts.shape, generator=torch.Generator().manual_seed(1))
        out = evaluate(truth[torch.arange(47, -1, -1)], truth, t, hausdorff=False)
        assert out["symmetric_vertex_error"] == out["mean_vertex_error"] and out["symmetry_index"] == 0
        assert out["symmetric_vertex_error_fraction"] == out["mean_vertex_error_fraction"]

    def test_headline(self):
        assert headline_metric(1) == "mean_vertex_error" and headline_metric(4) == "symmetric_vertex_error"


class TestSymmetricLoss:
    @pytest.fixture
    def setup(self):
        t = sft.Template.grid(1.0, 1.0, 4, 4, texture="plain")
        g = torch.Generator().manual_seed(0)
        truth = t.verts[None].double() + 0.1 * torch.randn(3, 16, 3, generator=g, dtype=torch.float64)
        return t, t.symmetries(), truth, g

    def test_relabelled_truth_has_zero_loss(self, setup):
        t, sym, truth, _ = setup
        rows = torch.tensor([2, 0, 7])
        pred = torch.stack([truth[b, sym[s]] for b, s in enumerate(rows.tolist())])
        assert float(symmetric_vertex_loss(pred, truth, sym)) == 0.0
        target, index = symmetric_truth(pred, truth, sym)
        assert index.tolist() == rows.tolist() and torch.equal(target, pred)
        assert float((pred - truth).pow(2).sum(-1).mean()) > 0.1  # the plain displacement is not zero
        losses = deformnet_losses(pred, truth, t.faces, t.uvs, t.verts, DeformLossWeights(1.0, 0.3, 1000.0, 0.0),
                                  symmetries=sym)
        assert float(losses["displacement"]) == 0.0
        assert float(losses["normal"]) == pytest.approx(0.0, abs=1e-20) and float(losses["curvature"]) == pytest.approx(0.0, abs=1e-20)

    def test_against_brute_force(self, setup):
        _, sym, truth, g = setup
        pred = truth[:, sym[3]] + 0.2 * torch.randn(truth.shape, generator=g, dtype=torch.float64)
        per_sample = []
        for b in range(truth.shape[0]):
            per_sample.append(min(
                sum(sum((pred[b, i, k] - truth[b, p[i], k]).item() ** 2 for k in range(3)) for i in range(16)) / 16
                for p in sym.tolist()
            ))
        assert float(symmetric_vertex_loss(pred, truth, sym)) == pytest.approx(sum(per_sample) / len(per_sample), rel=1e-12)

    def test_gradient(self, setup):
        _, sym, truth, g = setup
        pred = (truth[:, sym[1]] + 0.05 * torch.randn(truth.shape, generator=g, dtype=torch.float64)).requires_grad_()
        loss = symmetric_vertex_loss(pred, truth, sym)
        (grad,) = torch.autograd.grad(loss, pred)
        assert torch.isfinite(grad).all() and grad.abs().max() > 0
        # the gradient is that of the displacement against the chosen relabelling
        assert torch.allclose(grad, 2 * (pred - truth[:, sym[1]]).detach() / (3 * 16))

    def test_gradcheck(self, setup):
        _, sym, truth, g = setup
        pred = (truth[:, sym[6]] + 0.05 * torch.randn(truth.shape, generator=g, dtype=torch.float64)).requires_grad_()
        truth = truth.clone().requires_grad_()
        assert torch.autograd.gradcheck(lambda p, q: symmetric_vertex_loss(p, q, sym), (pred, truth))

    def test_none_is_todays_loss(self, setup):
        t, sym, truth, g = setup
        pred = truth + 0.1 * torch.randn(truth.shape, generator=g, dtype=torch.float64)
        weights = DeformLossWeights(1.0, 0.3, 1000.0, 1.0)
        plain = deformnet_losses(pred, truth, t.faces, t.uvs, t.verts, weights)
        identity = deformnet_losses(pred, truth, t.faces, t.uvs, t.verts, weights, symmetries=sym[:1])
        for key in plain:
            assert torch.equal(plain[key], identity[key]), key
        both = deformnet_losses(pred, truth, t.faces, t.uvs, t.verts, weights, symmetries=sym)
        assert float(both["displacement"]) <= float(plain["displacement"])

    def test_exception(self, setup):
        _, sym, truth, _ = setup
        with pytest.raises(InputError, match=r"symmetries must be an \(S, 16\) int64 tensor"):
            symmetric_vertex_loss(truth, truth, sym.int())
        with pytest.raises(ValueError, match=r"pred and truth must both be \(B, V, 3\)"):
            symmetric_vertex_loss(truth[0], truth[0], sym)


def test_bench_headline_on_a_plain_cloth(tmp_path):
    import json

    from sft.data import generate_split
    from sft.eval.bench import run_bench
    from sft.schemas import validate

    template = sft.Template.grid(1.0, 1.4, 6, 8, texture="plain", texture_px_per_unit=32)
    generate_split(tmp_path / "data", split="test", template=template, texture="plain", count=1, image_size=(48, 48),
                   workers=1, seed=1, progress=False)
    summary = run_bench(tmp_path / "data" / "test", methods=["template"], out=tmp_path / "bench", progress=False,
                        hausdorff=False, figure_samples=1)
    assert summary["headline"] == "symmetric_vertex_error" and summary["symmetries"] == 4
    metrics = summary["methods"]["template"]["metrics"]
    assert metrics["symmetric_vertex_error"]["mean"] <= metrics["mean_vertex_error"]["mean"]
    saved = json.loads((tmp_path / "bench" / "results.json").read_text())
    validate(saved, "bench-results")
    assert saved["headline"] == "symmetric_vertex_error"
    assert "symmetric_vertex_error_mean" in (tmp_path / "bench" / "results.csv").read_text().splitlines()[0]
    assert "Headline error: `symmetric_vertex_error`" in (tmp_path / "bench" / "report.md").read_text()
