import pytest
import torch

import sft.geometry.chamfer as chamfer_module
from sft.geometry import ChamferResult, chamfer_distance


def _direction_reference(a, b, a_mask, b_mask, a_w, squared):
    """Triple loop: for each valid a_i, scan every valid b_j and every coordinate."""
    num, den = 0.0, 0.0
    for i in range(len(a)):
        if not a_mask[i]:
            continue
        best = None
        for j in range(len(b)):
            if not b_mask[j]:
                continue
            d = 0.0
            for k in range(len(a[i])):
                d += (a[i][k] - b[j][k]) ** 2
            best = d if best is None else min(best, d)
        if best is None:
            continue
        num += a_w[i] * (best if squared else best**0.5)
        den += a_w[i]
    return num / den if den > 0 else 0.0


def _chamfer_reference(x, y, x_mask, y_mask, x_w, y_w, squared=True):
    out = []
    for b in range(x.shape[0]):
        args = [t[b].tolist() for t in (x, y, x_mask, y_mask, x_w, y_w)]
        xy = _direction_reference(args[0], args[1], args[2], args[3], args[4], squared)
        yx = _direction_reference(args[1], args[0], args[3], args[2], args[5], squared)
        out.append((xy, yx))
    return torch.tensor(out, dtype=torch.float64)


@pytest.fixture
def clouds():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(3, 7, 3, generator=g, dtype=torch.float64)
    y = torch.randn(3, 9, 3, generator=g, dtype=torch.float64)
    x_mask = torch.rand(3, 7, generator=g) > 0.3
    y_mask = torch.rand(3, 9, generator=g) > 0.3
    x_mask[:, 0] = y_mask[:, 0] = True
    x_w = torch.rand(3, 7, generator=g, dtype=torch.float64) + 0.1
    y_w = torch.rand(3, 9, generator=g, dtype=torch.float64) + 0.1
    return x, y, x_mask, y_mask, x_w, y_w


class TestChamferDistance:
    def test_smoke(self, clouds):
        x, y = clouds[:2]
        res = chamfer_distance(x, y)
        assert isinstance(res, ChamferResult)
        assert res.distance.shape == () and res.x_to_y.shape == res.y_to_x.shape == (3,)
        assert res.x_nn.shape == (3, 7) and res.y_nn.shape == (3, 9)
        with pytest.raises(Exception):
            res.distance = None  # frozen

    @pytest.mark.parametrize("squared", [True, False])
    def test_against_reference(self, clouds, squared):
        x, y, x_mask, y_mask, x_w, y_w = clouds
        res = chamfer_distance(
            x, y, x_mask=x_mask, y_mask=y_mask, x_weights=x_w, y_weights=y_w, squared=squared, reduction="none"
        )
        ref = _chamfer_reference(x, y, x_mask, y_mask, x_w, y_w, squared)
        torch.testing.assert_close(res.x_to_y, ref[:, 0])
        torch.testing.assert_close(res.y_to_x, ref[:, 1])
        torch.testing.assert_close(res.distance, ref.sum(dim=1))
        # indices point at valid neighbours, -1 where the point itself is masked
        assert (res.x_nn[~x_mask] == -1).all() and y_mask.gather(1, res.x_nn.clamp_min(0))[x_mask].all()

    def test_unweighted_is_eq9(self, clouds):
        x, y = clouds[:2]
        ones_x, ones_y = torch.ones(3, 7, dtype=torch.bool), torch.ones(3, 9, dtype=torch.bool)
        ref = _chamfer_reference(x, y, ones_x, ones_y, ones_x.double(), ones_y.double())
        res = chamfer_distance(x, y)
        torch.testing.assert_close(res.distance, ref.sum(dim=1).mean())
        torch.testing.assert_close(chamfer_distance(x, y, reduction="sum").distance, ref.sum())

    def test_identical_and_translated(self, clouds):
        x = clouds[0]
        perm = torch.randperm(7, generator=torch.Generator().manual_seed(3))
        res = chamfer_distance(x, x[:, perm])
        assert res.distance.item() == 0.0
        assert (perm[res.x_nn] == torch.arange(7)).all()
        t = torch.tensor([0.3, -1.2, 2.0], dtype=torch.float64)
        p = torch.randn(1, 1, 3, dtype=torch.float64)
        one = chamfer_distance(p, p + t, reduction="none")
        sq = (t * t).sum()
        torch.testing.assert_close(one.x_to_y, sq[None])
        torch.testing.assert_close(one.y_to_x, sq[None])
        torch.testing.assert_close(chamfer_distance(p, p + t, squared=False).x_to_y, t.norm()[None])

    def test_far_from_origin_float32(self):
        # depth clouds sit far from the origin; the nearest-neighbour search must not lose the
        # 1e-2 spacing to cancellation at |x| ~ 1e3 in float32
        j, i = torch.meshgrid(torch.arange(20.0), torch.arange(20.0), indexing="ij")
        x = torch.stack([i * 1e-2, j * 1e-2, torch.zeros_like(i)], -1).reshape(1, -1, 3) + 1000.0
        perm = torch.randperm(400, generator=torch.Generator().manual_seed(0))
        res = chamfer_distance(x, x[:, perm])
        assert (perm[res.x_nn[0]] == torch.arange(400)).all()
        assert res.distance.item() == 0.0

    def test_empty_sets(self, clouds):
        x, y = clouds[:2]
        x = x.clone().requires_grad_(True)
        x_mask = torch.ones(3, 7, dtype=torch.bool)
        y_mask = torch.ones(3, 9, dtype=torch.bool)
        x_mask[1] = False  # batch 1: no valid x
        y_mask[2] = False  # batch 2: no valid y
        res = chamfer_distance(x, y, x_mask=x_mask, y_mask=y_mask, reduction="none")
        assert res.distance[1] == 0 and res.distance[2] == 0 and res.distance[0] > 0
        assert (res.x_nn[1:] == -1).all() and (res.y_nn[1:] == -1).all()
        res.distance.sum().backward()
        assert torch.isfinite(x.grad).all() and (x.grad[1:] == 0).all()
        zero = chamfer_distance(x[:, :0], y)
        assert zero.distance.item() == 0 and zero.y_nn.eq(-1).all()

    def test_masked_points_are_ignored(self, clouds):
        x, y = clouds[:2]
        y_mask = torch.ones(3, 9, dtype=torch.bool)
        y_mask[:, -1] = False
        far = y.clone()
        far[:, -1] = x[:, 0] + 1e-9  # would be the nearest neighbour of x_0 if it counted
        torch.testing.assert_close(
            chamfer_distance(x, far, y_mask=y_mask).distance, chamfer_distance(x, y[:, :-1]).distance
        )

    def test_chunking(self, clouds, monkeypatch):
        x, y, x_mask, y_mask, x_w, y_w = clouds
        kwargs = dict(x_mask=x_mask, y_mask=y_mask, x_weights=x_w, y_weights=y_w, reduction="none", search="matmul")
        full = chamfer_distance(x, y, **kwargs)
        monkeypatch.setattr(chamfer_module, "_CHUNK_BYTES", 3 * 9 * 8 * 2)  # two rows per block
        chunked = chamfer_distance(x, y, **kwargs)
        torch.testing.assert_close(chunked.distance, full.distance, rtol=0, atol=0)
        assert torch.equal(chunked.x_nn, full.x_nn) and torch.equal(chunked.y_nn, full.y_nn)

    @pytest.mark.parametrize("n", [3000, pytest.param(20000, marks=pytest.mark.slow)])
    def test_memory_budget(self, monkeypatch, n):
        # every pairwise-distance block stays under 128 MiB, so 20k x 20k points need ~0.13 GB, not 1.6
        blocks = []
        real = torch.baddbmm

        def spy(*args, **kwargs):
            out = real(*args, **kwargs)
            blocks.append(out.numel() * out.element_size())
            return out

        monkeypatch.setattr(chamfer_module.torch, "baddbmm", spy)
        g = torch.Generator().manual_seed(0)
        x = torch.rand(1, n, 3, generator=g)
        y = torch.rand(1, 20000, 3, generator=g)
        res = chamfer_distance(x, y, search="matmul")
        assert max(blocks) <= 128 * 2**20 and len(blocks) > 2
        assert torch.isfinite(res.distance)

    def test_detach(self, clouds):
        x = clouds[0].clone().requires_grad_(True)
        res = chamfer_distance(x, clouds[1]).detach()
        assert not res.distance.requires_grad

    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_dtype(self, dtype, devices, clouds):
        for device in devices:
            x, y = (t.to(device=device, dtype=dtype) for t in clouds[:2])
            res = chamfer_distance(x, y, x_weights=clouds[4].to(device))
            assert res.distance.dtype == res.x_to_y.dtype == dtype
            assert res.distance.device.type == device.type and res.x_nn.dtype == torch.long

    def test_gradcheck(self, clouds):
        x, y, x_mask, y_mask, x_w, y_w = (t[:2, :5] for t in clouds)
        x, y, x_w = x.clone().requires_grad_(True), y.clone().requires_grad_(True), x_w.clone().requires_grad_(True)

        def fn(a, b, w):
            return chamfer_distance(a, b, x_mask=x_mask, y_mask=y_mask, x_weights=w, reduction="none").distance

        assert torch.autograd.gradcheck(fn, (x, y, x_w))
        assert torch.autograd.gradcheck(lambda a, b: chamfer_distance(a, b, squared=False).distance, (x, y))

    def test_exception(self, clouds):
        x, y = clouds[:2]
        with pytest.raises(ValueError, match=r"x must have shape \(B, N, D\), got \(7, 3\)"):
            chamfer_distance(x[0], y)
        with pytest.raises(ValueError, match=r"y must have shape \(B, M, D\) with B=3, D=3 as in x, got \(3, 9, 2\)"):
            chamfer_distance(x, y[..., :2])
        with pytest.raises(TypeError, match="x and y must have the same dtype"):
            chamfer_distance(x, y.float())
        with pytest.raises(TypeError, match="x_mask must be a bool tensor, got torch.float32"):
            chamfer_distance(x, y, x_mask=torch.ones(3, 7))
        with pytest.raises(ValueError, match=r"y_mask must have shape \(3, 9\), got \(3, 7\)"):
            chamfer_distance(x, y, y_mask=torch.ones(3, 7, dtype=torch.bool))
        with pytest.raises(ValueError, match="x_weights must be non-negative"):
            chamfer_distance(x, y, x_weights=-torch.ones(3, 7))
        with pytest.raises(ValueError, match=r"reduction must be one of .* got 'avg'"):
            chamfer_distance(x, y, reduction="avg")
        with pytest.raises(TypeError, match="x must be a floating point tensor"):
            chamfer_distance(x.long(), y)


class TestChamferSearch:
    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_kdtree_matches_dense(self, dtype):
        # random clouds have no ties: both searches must pick the same neighbours
        g = torch.Generator().manual_seed(1)
        x = torch.rand(2, 300, 3, generator=g, dtype=dtype)
        y = torch.rand(2, 250, 3, generator=g, dtype=dtype)
        x_mask = torch.rand(2, 300, generator=g) > 0.2
        y_mask = torch.rand(2, 250, generator=g) > 0.2
        kw = dict(x_mask=x_mask, y_mask=y_mask, reduction="none")
        tree = chamfer_distance(x, y, search="kdtree", **kw)
        dense = chamfer_distance(x, y, search="matmul", **kw)
        assert torch.equal(tree.x_nn, dense.x_nn) and torch.equal(tree.y_nn, dense.y_nn)
        torch.testing.assert_close(tree.distance, dense.distance, rtol=0, atol=0)
        assert (tree.x_nn[~x_mask] == -1).all() and (tree.y_nn[~y_mask] == -1).all()

    def test_kdtree_against_loop(self, clouds):
        x, y, x_mask, y_mask, x_w, y_w = clouds
        res = chamfer_distance(x, y, x_mask=x_mask, y_mask=y_mask, x_weights=x_w, y_weights=y_w,
                               reduction="none", search="kdtree")
        ref = _chamfer_reference(x, y, x_mask, y_mask, x_w, y_w)
        torch.testing.assert_close(torch.stack([res.x_to_y, res.y_to_x], 1), ref)

    def test_kdtree_gradient_equals_dense(self):
        g = torch.Generator().manual_seed(2)
        x = torch.rand(1, 100, 3, generator=g, dtype=torch.float64, requires_grad=True)
        y = torch.rand(1, 120, 3, generator=g, dtype=torch.float64)
        grads = []
        for search in ("kdtree", "matmul"):
            (gx,) = torch.autograd.grad(chamfer_distance(x, y, search=search).distance, x)
            grads.append(gx)
        torch.testing.assert_close(grads[0], grads[1], rtol=0, atol=0)

    def test_auto_picks_by_size_and_finiteness(self, monkeypatch):
        calls = []
        real = chamfer_module._nearest_kdtree
        monkeypatch.setattr(chamfer_module, "_nearest_kdtree", lambda *a: calls.append(1) or real(*a))
        big = torch.rand(1, 100, 3)
        chamfer_distance(big, big + 0.1)
        assert len(calls) == 2  # one search per direction
        chamfer_distance(big[:, :10], big)  # too small for a tree
        bad = big.clone()
        bad[0, 0, 0] = float("nan")
        chamfer_distance(bad, big)  # NaN: the dense search, no error
        assert len(calls) == 2

    def test_search_errors(self):
        x = torch.rand(1, 100, 3)
        with pytest.raises(ValueError, match="search must be one of"):
            chamfer_distance(x, x, search="ball")
        bad = x.clone()
        bad[0, 3, 1] = float("inf")
        with pytest.raises(ValueError, match="search='kdtree' needs finite points"):
            chamfer_distance(bad, x, search="kdtree")
        if torch.cuda.is_available():
            with pytest.raises(ValueError, match="needs CPU tensors"):
                chamfer_distance(x.cuda(), x.cuda(), search="kdtree")
