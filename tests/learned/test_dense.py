"""The dense-correspondence network: crop camera, exact targets, the symmetric loss, matches,
checkpoints, training, and its start in ``hybrid``."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import sft
from sft.data.generate import generate_split
from sft.errors import InputError
from sft.family import ClothFamily
from sft.learned import dense as D
from sft.learned.dense import (DenseCorrespondenceNet, DenseNetConfig, crop_camera, dense_inputs, dense_matches,
                               dense_state, dense_targets, load_dense_model, plane_symmetries, rest_coordinates,
                               symmetric_dense_loss)
from sft.render.cameras import CAMERA_SAMPLINGS
from sft.training.dense import DenseTrainConfig, _mirror, dense_errors, train_dense

SMALL = DenseNetConfig(image_size=32, output_size=16, widths=(4, 4, 4, 4))
FAMILY = ClothFamily(shorter_verts=(4, 5), aspect=(1.0, 2.0), exclude_aspect=())


def _camera(template: sft.Template, size: int = 48) -> sft.Camera:
    s = template.shorter_side
    return sft.Camera.look_at(eye=[0.2 * s, -1.5 * s, 3.0 * s], width=size, height=size, fov_deg=60)


def _observation(template: sft.Template, verts: torch.Tensor | None = None, size: int = 48) -> sft.Observation:
    from sft.render import render_template

    cam = _camera(template, size)
    r = render_template(template, cam, verts)
    return sft.Observation(rgb=r.rgb[0], depth=r.depth[0], normals=r.normals[0], mask=r.mask[0], camera=cam)


def _bent(template: sft.Template) -> torch.Tensor:
    """The template bent along its longer side into an arc (no stretch): a non-flat truth."""
    v = template.verts.clone().double()
    y = v[:, 1]
    radius = 0.6 * template.shorter_side
    v[:, 1] = radius * torch.sin(y / radius)
    v[:, 2] = radius * (1 - torch.cos(y / radius))
    return v.float()


class TestGeometry:
    def test_plane_symmetries(self):
        rect = sft.Template.grid(1.0, 1.5, 4, 6)
        square = sft.Template.grid(1.0, 1.0, 5, 5)
        for t, n in ((rect, 4), (square, 8)):
            maps = plane_symmetries(t, dtype=torch.float64)
            assert len(maps) == n
            p = rest_coordinates(t)
            # each map takes the rest grid onto itself (the set of positions is kept)
            for a in maps:
                q = p @ a.T
                assert torch.cdist(q, p).min(1).values.max() < 1e-9
            assert len({tuple(a.reshape(-1).tolist()) for a in maps}) == n

    def test_texture_symmetries(self):
        assert len(D.texture_symmetries(sft.Template.grid(1.0, 1.5, 4, 6))) == 1  # the procedural texture
        assert len(D.texture_symmetries(sft.Template.grid(1.0, 1.5, 4, 6, texture="plain"))) == 4
        square = D.texture_symmetries(sft.Template.grid(1.0, 1.0, 5, 5, texture="plain"))
        assert len(square) == 8 and torch.equal(square[0], torch.eye(2))

    def test_rest_coordinates(self):
        t = sft.Template.grid(2.0, 3.0, 5, 7)
        p = rest_coordinates(t)
        assert torch.allclose(p.amin(0), torch.tensor([-0.5, -0.75], dtype=torch.float64))
        assert torch.allclose(p.amax(0), torch.tensor([0.5, 0.75], dtype=torch.float64))

    def test_crop_camera_against_the_full_image(self):
        t = sft.Template.grid(1.0, 1.5, 4, 6)
        cam = _camera(t, 64)
        box = (30.3, 27.9, 41.0)
        crop = crop_camera(cam, box, 16)
        pts = torch.tensor([[[0.1, 0.2, 0.0], [-0.4, 0.6, 0.1], [0.3, -0.5, 0.05]]])
        full = cam.project(pts)[0].double()
        small = crop.project(pts)[0].double()
        cx, cy, side = box
        expect = torch.stack([(full[:, 0] + 0.5 - (cx - side / 2)) * 16 / side - 0.5,
                              (full[:, 1] + 0.5 - (cy - side / 2)) * 16 / side - 0.5], 1)
        assert torch.allclose(small, expect, atol=1e-4)

    def test_targets_against_ray_plane_intersection(self):
        """A flat cloth at rest: the point seen at each crop pixel is the ray's hit on z = 0."""
        t = sft.Template.grid(1.0, 1.5, 4, 6)
        obs = _observation(t, size=64)
        _, box = dense_inputs(obs, t, DenseNetConfig(image_size=32, output_size=16, widths=(4, 4, 4, 4)))
        target, hit = dense_targets(t.verts, t, obs.camera, box, 16)
        crop = crop_camera(obs.camera, box, 16).to(dtype=torch.float64)
        assert hit.sum() > 50
        for v, u in torch.nonzero(hit)[::7].tolist():
            origin = crop.center[0]
            far = crop.unproject(torch.tensor([[[float(u), float(v)]]], dtype=torch.float64),
                                 torch.ones(1, 1, dtype=torch.float64))[0, 0]
            d = far - origin
            world = origin + d * (-origin[2] / d[2])
            expect = (world[:2] - 0.5 * (t.verts[:, :2].amin(0) + t.verts[:, :2].amax(0)).double()) / t.shorter_side
            assert torch.allclose(target[:, v, u].double(), expect, atol=2e-3)


class TestMirror:
    def test_a_mirrored_sample_is_the_mirror_images_own(self):
        # the camera's x axis is the world's, through x = 0: the world's mirror in x is the image's
        t = sft.Template.grid(1.0, 1.5, 8, 12, texture="plain")
        turn = torch.tensor(np.radians(25.0), dtype=torch.float32)
        rot = torch.tensor([[torch.cos(turn), -torch.sin(turn), 0.0], [torch.sin(turn), torch.cos(turn), 0.0],
                            [0.0, 0.0, 1.0]])
        truth = (_bent(t) - torch.tensor([0.0, 0.4, 0.0])) @ rot.T
        mirrored = truth * torch.tensor([-1.0, 1.0, 1.0])
        s = t.shorter_side
        cam = sft.Camera.look_at(eye=[0.0, -1.5 * s, 3.0 * s], width=96, height=96, fov_deg=60)
        config = DenseNetConfig(image_size=64, output_size=32, widths=(4, 4, 4, 4))

        def sample(verts):
            from sft.render import render_template

            r = render_template(t, cam, verts)
            obs = sft.Observation(rgb=r.rgb[0], depth=r.depth[0], normals=r.normals[0], mask=r.mask[0], camera=cam)
            images, box = dense_inputs(obs, t, config)
            target, hit = dense_targets(verts, t, cam, box, config.output_size)
            return {"images": images[None], "target": target[None], "hit": hit[None]}

        a, b = sample(truth), sample(mirrored)
        flipped = _mirror(a, torch.tensor([True]))
        assert torch.equal(_mirror(a, torch.tensor([False]))["images"], a["images"])
        inside = (flipped["images"][0, 4] > 0.5) & (b["images"][0, 4] > 0.5)
        assert inside.sum() > 0.95 * (b["images"][0, 4] > 0.5).sum()
        normals = (flipped["images"][0, 5:8] - b["images"][0, 5:8]).norm(dim=0)[inside]
        assert normals.median() < 0.05  # the x component's sign changes with the image
        both = flipped["hit"][0] & b["hit"][0]
        assert both.sum() > 0.9 * b["hit"][0].sum()
        gap = (flipped["target"][0] - b["target"][0]).norm(dim=0)[both]
        assert gap.median() < 0.02 and gap.mean() < 0.05  # the same rest position at the mirrored pixel


    def test_mirror_averaging_brings_the_mirror_prediction_into_the_same_labelling(self):
        class Fake(torch.nn.Module):
            """p from the depth; its x changes sign with the normals' x (so on the mirror image
            the prediction comes in the mirrored labelling)."""
            config = DenseNetConfig(image_size=32, output_size=16, widths=(4, 4, 4, 4))

            def forward(self, x):
                d = torch.nn.functional.avg_pool2d(x[:, 3:4], 2) + 0.1
                sign = torch.sign(x[:, 5].sum((1, 2)))[:, None, None, None]
                return torch.cat([d * sign, 0.5 * d, torch.full_like(d, -1.0)], 1)

        t = sft.Template.grid(1.0, 1.5, 6, 9, texture="plain")
        obs = _observation(t, _bent(t), size=48)
        p, err, box = D.predict_dense(Fake(), obs, t)
        q, err_m, box_m = D.predict_dense(Fake(), obs, t, mirror=True)
        assert box == box_m and float(p[0].abs().max()) > 0.05
        assert torch.allclose(q, p, atol=1e-6) and torch.allclose(err_m, err, atol=1e-6)


class TestLoss:
    def test_zero_for_a_relabelled_truth_and_gradient(self):
        t = sft.Template.grid(1.0, 1.5, 4, 6)
        maps = plane_symmetries(t)[None]  # (1, 4, 2, 2)
        target = torch.randn(1, 2, 5, 5)
        valid = torch.rand(1, 5, 5) > 0.3
        for k in range(4):
            pred = torch.cat([torch.einsum("ij,bjhw->bihw", maps[0, k], target), torch.zeros(1, 1, 5, 5)], 1)
            loss, _, index = symmetric_dense_loss(pred, target, valid, maps)
            assert float(loss) < 1e-6 and int(index) == k
        pred = torch.randn(1, 3, 5, 5, dtype=torch.float64, requires_grad=True)
        loss, head, _ = symmetric_dense_loss(pred, target.double(), valid, maps.double())
        (loss + head).sum().backward()
        assert pred.grad[:, :2].abs().sum() > 0 and pred.grad[:, 2].abs().sum() > 0
        assert torch.all(pred.grad[:, :, ~valid[0]] == 0)

    def test_against_a_loop(self):
        maps = plane_symmetries(sft.Template.grid(1.0, 1.0, 3, 3))[None].expand(2, -1, -1, -1)
        pred, target = torch.randn(2, 3, 4, 4), torch.randn(2, 2, 4, 4)
        valid = torch.rand(2, 4, 4) > 0.4
        loss, _, _ = symmetric_dense_loss(pred, target, valid, maps)
        for b in range(2):
            best = min(float(np.mean([float((pred[b, :2, i, j] - a @ target[b, :, i, j]).norm())
                                      for i, j in torch.nonzero(valid[b]).tolist()])) for a in maps[b])
            assert float(loss[b]) == pytest.approx(best, rel=1e-5)


class TestMatches:
    def test_exact_prediction_gives_matches_on_the_surface(self, monkeypatch):
        t = sft.Template.grid(1.0, 1.5, 6, 9)
        truth = _bent(t)
        obs = _observation(t, truth, size=64)
        config = DenseNetConfig(image_size=64, output_size=32, widths=(4, 4, 4, 4))
        model = DenseCorrespondenceNet(config)

        def exact(model, obs, template, mirror=False):
            _, box = dense_inputs(obs, template, model.config)
            p, hit = dense_targets(truth, template, obs.camera, box, model.config.output_size)
            return p, torch.where(hit, 0.01, 1.0), box

        monkeypatch.setattr(D, "predict_dense", exact)
        m = dense_matches(model, obs, t, count=150)
        assert 100 <= len(m) <= 150 and m.counts["dense_kept"] == len(m)
        assert m.from_colour is False  # made from depth and normals: a depth-only refinement keeps them
        on_truth = m.surface_points(truth.numpy(), t.faces.numpy())
        gap = np.linalg.norm(on_truth - m.points, axis=1)
        # the observed depth is the nearest pixel's, so the gap is about a pixel's footprint
        assert np.median(gap) < 0.03 * t.shorter_side
        proj = obs.camera.project(torch.from_numpy(on_truth).float()[None])[0].numpy()
        assert np.median(np.linalg.norm(proj - m.pixels, axis=1)) < 1.0
        # an error threshold below every pixel's leaves none
        assert len(dense_matches(model, obs, t, max_error=0.001)) == 0

    def test_not_a_grid(self):
        t = sft.Template.grid(1.0, 1.5, 4, 6)
        bumpy = sft.Template(t.verts + torch.tensor([0.0, 0.0, 0.1]) * torch.rand(len(t.verts), 1), t.faces, t.uvs,
                             t.texture)
        with pytest.raises(InputError, match="not a regular grid; the dense-correspondence network"):
            dense_inputs(_observation(t), bumpy, SMALL)


class TestCheckpoint:
    def test_round_trip_and_errors(self, tmp_path):
        model = DenseCorrespondenceNet(SMALL)
        torch.save(dense_state(model), tmp_path / "m.pt")
        back = load_dense_model(tmp_path / "m.pt")
        x = torch.randn(1, 10, 32, 32)
        assert torch.allclose(back(x), model.eval()(x))
        torch.save({"format": "other"}, tmp_path / "bad.pt")
        with pytest.raises(InputError, match="not a dense-correspondence checkpoint"):
            load_dense_model(tmp_path / "bad.pt")
        state = dense_state(model)
        state["config"]["widths"] = [8, 8, 8, 8]
        torch.save(state, tmp_path / "wrong.pt")
        with pytest.raises(InputError, match="do not fit"):
            load_dense_model(tmp_path / "wrong.pt")
        family = dense_state(DenseCorrespondenceNet(DenseNetConfig(**{**SMALL.to_dict(), "family": FAMILY.to_dict()})))
        torch.save(family, tmp_path / "fam.pt")
        with pytest.raises(InputError, match="another family"):
            load_dense_model(tmp_path / "fam.pt", sft.Template.grid(1.0, 4.0, 4, 16))

    def test_exported_weights_in_both_precisions(self, tmp_path):
        from sft.learned.dense import export_dense_weights

        model = DenseCorrespondenceNet(DenseNetConfig(image_size=32, output_size=16, widths=(16, 16, 24, 32)))
        torch.save(dense_state(model), tmp_path / "m.pt")
        half = export_dense_weights(tmp_path / "m.pt", tmp_path / "half.pt")
        small = export_dense_weights(tmp_path / "m.pt", tmp_path / "int8.pt", precision="int8")
        assert small.stat().st_size < 0.7 * half.stat().st_size
        x = torch.randn(2, 10, 32, 32)
        y = model.eval()(x)
        for path, tol in ((half, 1e-2), (small, 5e-2)):
            back = load_dense_model(path)
            assert back.config == model.config
            torch.testing.assert_close(back(x), y, rtol=tol, atol=tol * y.abs().max().item())

    def test_a_model_for_one_cloth_is_refused_for_another(self, tmp_path):
        t = sft.Template.grid(1.0, 1.5, 4, 6)
        config = DenseNetConfig(**{**SMALL.to_dict(), "template": D.template_key(t)})
        torch.save(dense_state(DenseCorrespondenceNet(config)), tmp_path / "one.pt")
        assert D.dense_model_for(t, tmp_path / "one.pt").config.template == D.template_key(t)
        with pytest.raises(InputError, match="another cloth .*texture_sha1"):
            D.dense_model_for(sft.Template.grid(1.0, 1.5, 4, 6, texture="plain"), tmp_path / "one.pt")
        with pytest.raises(InputError, match="another cloth .*num_verts"):
            D.dense_model_for(sft.Template.grid(1.0, 1.5, 5, 7), tmp_path / "one.pt")
        with pytest.raises(InputError, match="no dense-correspondence weights"):
            D.dense_model_for(t, tmp_path / "missing.pt")

    @pytest.mark.parametrize("bad", [dict(image_size=40), dict(output_size=20), dict(widths=(4, 4)),
                                     dict(crop_margin=1.5), dict(image_size=True)])
    def test_config_errors(self, bad):
        with pytest.raises(InputError):
            DenseNetConfig(**{**SMALL.to_dict(), **bad})

    def test_shape(self):
        assert DenseCorrespondenceNet(SMALL)(torch.randn(2, 10, 32, 32)).shape == (2, 3, 16, 16)


@pytest.mark.slow
def test_train_resume_and_hybrid_start(tmp_path):
    generate_split(tmp_path / "data", split="train", count=6, image_size=(32, 32), progress=False, workers=1, family=FAMILY,
                   camera_sampling=CAMERA_SAMPLINGS["varied"], seed=0)
    first = train_dense(tmp_path / "data" / "train", tmp_path / "run", DenseTrainConfig(epochs=2, batch_size=2),
                        net=SMALL, progress=False)
    assert len(first["history"]) == 2 and np.isfinite(first["best_val_error"])
    again = train_dense(tmp_path / "data" / "train", tmp_path / "run", DenseTrainConfig(epochs=3, batch_size=2), progress=False)
    assert [h["epoch"] for h in again["history"]] == [1, 2, 3]
    model = load_dense_model(tmp_path / "run" / "best.pt")
    assert model.config.family == FAMILY.to_dict()
    # `sft train --model dense --widths` makes a network of those channels
    from click.testing import CliRunner

    from sft_cli.main import cli

    res = CliRunner().invoke(cli, ["train", "--model", "dense", "--widths", "4,8,8,12", "--data", str(tmp_path / "data" / "train"),
                                   "--out", str(tmp_path / "cli"), "--epochs", "1", "--batch-size", "2"])
    assert res.exit_code == 0, res.output
    assert load_dense_model(tmp_path / "cli" / "best.pt").config.widths == (4, 8, 8, 12)

    # each sample's error against the obvious loop: predict, ray-cast the truth, best symmetry
    errors = dense_errors(model, tmp_path / "data" / "train", 3, cache=tmp_path / "cache.pt")
    split = sft.data.load_split(tmp_path / "data" / "train")
    for i, e in enumerate(errors.tolist()):
        obs, t = split.observation(i), split.template_at(i)
        images, box = dense_inputs(obs, t, model.config)
        target, hit = dense_targets(split.verts(i), t, obs.camera, box, model.config.output_size)
        with torch.no_grad():
            p = model(images[None])[0, :2]
        valid = hit & (images[4, ::2, ::2] > 0.5)
        best = min(float((p - torch.einsum("ij,jhw->ihw", a, target)).norm(dim=0)[valid].mean())
                   for a in plane_symmetries(t))
        assert e == pytest.approx(best, rel=2e-2)  # the cached inputs are half precision
    assert torch.equal(dense_errors(model, tmp_path / "data" / "train", 3, cache=tmp_path / "cache.pt"), errors)
    assert len(dense_errors(model, tmp_path / "data" / "train")) == 6
    averaged = dense_errors(model, tmp_path / "data" / "train", 3, cache=tmp_path / "cache.pt", mirror=True)
    assert averaged.shape == (3,) and torch.isfinite(averaged).all() and not torch.equal(averaged, errors)

    # one cloth: the checkpoint records it, and its texture's symmetries alone are in the loss
    one = sft.Template.grid(1.0, 1.2, 5, 6)
    generate_split(tmp_path / "one", split="train", count=4, image_size=(32, 32), progress=False, workers=1, template=one, seed=1)
    tuned = train_dense(tmp_path / "one" / "train", tmp_path / "run-one", DenseTrainConfig(epochs=1, batch_size=2),
                        init=tmp_path / "run" / "best.pt", progress=False)
    assert np.isfinite(tuned["best_val_error"])
    assert load_dense_model(tmp_path / "run-one" / "best.pt").config.template == D.template_key(one)
    cache = torch.load(tmp_path / "run-one" / "inputs-0.pt", weights_only=True)
    assert all(torch.equal(c["maps"], torch.eye(2).expand(8, 2, 2)) for c in cache.values())

    from sft.pipeline.hybrid import HybridSettings, estimate_hybrid

    t = sft.Template.grid(1.0, 1.4, 5, 7, texture="plain")
    obs = _observation(t, _bent(t), size=32)
    s = HybridSettings().override([f"dense.checkpoint={tmp_path / 'run' / 'best.pt'}", "dense_start=true",
                                   "dense.max_error=100", "refine.iterations=3", "search.iterations=2"])
    r = estimate_hybrid(obs, t, s)
    assert r.info["dense_matches"] > 0 and r.info["starts_tried"] >= 2
    missing = estimate_hybrid(obs, t, s.override([f"dense.checkpoint={tmp_path / 'none.pt'}"]))
    assert "no dense-correspondence weights" in missing.info["dense"]


class TestHybridStart:
    def test_dense_start_competes_and_gives_its_landmarks(self, tmp_path, monkeypatch):
        import sft.pipeline.hybrid as H

        torch.save(dense_state(DenseCorrespondenceNet(DenseNetConfig(image_size=64, output_size=32, widths=(4, 4, 4, 4)))),
                   tmp_path / "d.pt")
        t = sft.Template.grid(1.0, 1.4, 6, 8, texture="plain")
        obs = _observation(t, _bent(t), size=64).without_rgb()
        seen = {}

        def last_start(obs, template, starts, **kw):  # the dense start (added last) wins the search
            seen["starts"] = len(starts)
            return len(starts) - 1, None, {}

        real = H.refine

        def capture(obs, template, init, settings, matches=None):
            seen["matches"] = matches
            return real(obs, template, init, settings.replace(iterations=1), matches=matches)

        monkeypatch.setattr(H, "best_start", last_start)
        monkeypatch.setattr(H, "refine", capture)
        base = [f"dense.checkpoint={tmp_path / 'd.pt'}", "dense.max_error=100"]
        r = H.estimate_hybrid(obs, t, H.HybridSettings().override(base + ["dense_landmarks=true"]))
        assert r.info["start"] == "dense" and r.info["landmarks"] == "dense"
        assert len(seen["matches"]) == r.info["dense_matches"] > 30
        assert "dense correspondences' start" in r.message
        r = H.estimate_hybrid(obs, t, H.HybridSettings().override(base))
        assert r.info["start"] == "dense" and "landmarks" not in r.info and len(seen["matches"]) == 0
        # off: no dense start at all
        r = H.estimate_hybrid(obs, t, H.HybridSettings().override(base + ["dense_start=false"]))
        assert "dense_matches" not in r.info and r.info["start"] != "dense"

    def test_auto_tries_the_dense_start_on_a_textured_cloth(self, tmp_path):
        """``dense_start='auto'`` on a cloth whose labelling the family model cannot tell: where the
        start search runs, the dense start is tried in the labelling the texture matches prefer
        when at least ``min_matches`` of them have depth, and in every labelling with fewer."""
        import sft.pipeline.hybrid as H

        torch.save(dense_state(DenseCorrespondenceNet(DenseNetConfig(image_size=64, output_size=32, widths=(4, 4, 4, 4)))),
                   tmp_path / "d.pt")
        t = sft.Template.grid(1.0, 1.4, 6, 8)  # the procedural texture: one labelling is right
        obs = _observation(t, _bent(t), size=64)
        base = [f"dense.checkpoint={tmp_path / 'd.pt'}", "dense.max_error=100", "starts=all", "refine.iterations=2",
                "search.iterations=1"]

        def fit(*extra):
            return H.estimate_hybrid(obs, t, H.HybridSettings().override(base + list(extra)))

        r, off = fit("min_matches=0"), fit("min_matches=0", "dense_start=false")
        assert len(r.info["dense_labelling_agreement"]) == 4 and r.info["dense_matches"] > 0
        assert "dense_matches" not in off.info
        assert r.info["starts_tried"] == off.info["starts_tried"] + 1  # one dense start, in the matches' labelling
        few = f"min_matches={r.info['matches'] + 1}"
        r, off = fit(few), fit(few, "dense_start=false")
        assert "dense_labelling_agreement" not in r.info and r.info["starts_tried"] == off.info["starts_tried"] + 4

    def test_an_asymmetric_texture_tries_every_labelling_without_matches(self, tmp_path, monkeypatch):
        import sft.pipeline.hybrid as H

        torch.save(dense_state(DenseCorrespondenceNet(DenseNetConfig(image_size=64, output_size=32, widths=(4, 4, 4, 4)))),
                   tmp_path / "d.pt")
        t = sft.Template.grid(1.0, 1.4, 6, 8)  # the procedural texture: one labelling is right
        obs = _observation(t, _bent(t), size=64).without_rgb()
        s = H.HybridSettings().override([f"dense.checkpoint={tmp_path / 'd.pt'}", "dense.max_error=100"])
        starts, info, found = H._dense_starts(obs, t, s, None)
        assert [n for n, _ in starts] == ["dense-0", "dense-1", "dense-2", "dense-3"]
        v0 = starts[0][1]
        from sft.family import grid_relabellings

        for (_, v), perm in zip(starts, grid_relabellings(8, 6)):
            assert torch.equal(v, v0[torch.from_numpy(perm)])
