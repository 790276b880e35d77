"""The family DeformNet: inputs, any grid, the symmetric loss, checkpoints, training."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import sft
from sft.data.generate import generate_split
from sft.errors import InputError
from sft.family import ClothFamily, ClothSpec, grid_relabellings, grid_rest
from sft.learned.general import (FamilyDeformNet, FamilyNetConfig, check_grid_template, crop_inputs, family_state,
                                 load_family_model, predict_family, prepare, vertex_queries)
from sft.render.cameras import CAMERA_SAMPLINGS
from sft.training.family import FamilyTrainConfig, symmetric_displacement_loss, train_family

SMALL_NET = FamilyNetConfig(image_size=32, feature_dim=16, hidden_dim=16, decoder_layers=3, fourier_frequencies=2)
FAMILY = ClothFamily(shorter_verts=(4, 5), aspect=(1.0, 2.0), exclude_aspect=())


def _observation(template: sft.Template, size: int = 48) -> sft.Observation:
    from sft.render import render_template

    cam = sft.Camera.look_at(eye=[0.2 * template.shorter_side, -1.5 * template.shorter_side, 3.0 * template.shorter_side],
                             width=size, height=size, fov_deg=60)
    r = render_template(template, cam)
    return sft.Observation(rgb=r.rgb[0], depth=r.depth[0], normals=r.normals[0], mask=r.mask[0], camera=cam)


def test_observe_helper_exists():
    t = sft.Template.grid(1.0, 1.5, 4, 6)
    obs = _observation(t)
    assert obs.mask.any()


class TestInputs:
    def test_queries_any_grid(self):
        for nx, ny in ((3, 3), (5, 9), (7, 4)):
            spec = ClothSpec(width=0.5 * (nx - 1), height=0.5 * (ny - 1), nx=nx, ny=ny)
            q = vertex_queries(torch.from_numpy(grid_rest(spec)), spec.shorter_side, 3)
            assert q.shape == (nx * ny, 3 + 12)
            # positions in shorter sides about the centre, and the log aspect
            assert float(q[:, :2].abs().max(0).values.min()) == pytest.approx(0.5)
            assert torch.allclose(q[:, 2], torch.full((nx * ny,), float(np.log(spec.aspect))))

    def test_queries_do_not_depend_on_the_physical_size(self):
        a = vertex_queries(torch.from_numpy(grid_rest(ClothSpec(0.3, 0.6, 4, 7))), 0.3, 4)
        b = vertex_queries(torch.from_numpy(grid_rest(ClothSpec(3.0, 6.0, 4, 7))), 3.0, 4)
        assert torch.allclose(a, b, atol=1e-5)

    def test_crop_keeps_the_cloth_and_drops_colour_on_request(self):
        t = sft.Template.grid(1.0, 1.5, 4, 6)
        obs = _observation(t)
        images, side = crop_inputs(obs, t.shorter_side, size=32, margin=0.1)
        assert images.shape == (8, 32, 32) and side > 0
        mask = images[4] > 0.5
        assert 0.2 < float(mask.float().mean()) < 0.9  # the cloth fills much of the crop
        assert float(images[3][~mask].abs().max()) == 0.0  # no depth off the cloth
        # the relative depth is about zero in the middle of the cloth (median subtracted)
        assert abs(float(images[3][mask].median())) < 0.2
        no_rgb, _ = crop_inputs(obs, t.shorter_side, size=32, margin=0.1, has_rgb=False)
        assert float(no_rgb[:3].abs().max()) == 0.0 and torch.equal(no_rgb[3:], images[3:])

    def test_not_a_grid(self):
        t = sft.Template.grid(1.0, 1.0, 3, 3)
        other = sft.Template(t.verts, t.faces, t.uvs, t.texture, grid_shape=None, name="mesh")
        with pytest.raises(InputError, match="not a regular grid"):
            check_grid_template(other)
        lifted = t.with_verts(t.verts + torch.tensor([0.0, 0.0, 1.0]) * t.verts[:, :1])
        with pytest.raises(InputError, match="flat"):
            check_grid_template(lifted)


class TestModel:
    def test_any_vertex_count_in_one_batch(self):
        torch.manual_seed(0)
        model = FamilyDeformNet(SMALL_NET)
        torch.nn.init.normal_(model.head.weight, std=0.1)
        qa = vertex_queries(torch.from_numpy(grid_rest(ClothSpec(1, 1, 3, 3))), 1.0, 2)
        qb = vertex_queries(torch.from_numpy(grid_rest(ClothSpec(1, 2, 3, 5))), 1.0, 2)
        queries = torch.stack([torch.nn.functional.pad(qa, (0, 0, 0, 6)), qb])
        images, globals_ = torch.randn(2, 8, 32, 32), torch.randn(2, 12)
        model.eval()
        out = model(images, globals_, queries)
        assert out.shape == (2, 15, 3)
        # a vertex's output depends on its own query only: the padded batch gives what one alone gives
        alone = model(images[:1], globals_[:1], qa[None])
        assert torch.allclose(out[0, :9], alone[0], atol=1e-6)

    def test_predicts_any_grid_template(self):
        model = FamilyDeformNet(FamilyNetConfig(image_size=32, feature_dim=16, hidden_dim=16, decoder_layers=3,
                                                fourier_frequencies=2, family=FAMILY.to_dict()))
        for t in (sft.Template.grid(0.3, 0.3, 7, 7), sft.Template.grid(2.0, 3.7, 5, 11)):
            verts = predict_family(model, _observation(t), t)
            assert verts.shape == (t.num_verts, 3)
            # zero-initialised head: the flat placement itself
            x = prepare(_observation(t), t, model.config)
            assert torch.allclose(verts, x["placed"], atol=1e-6)


class TestSymmetricLoss:
    def test_zero_for_a_relabelled_truth(self):
        torch.manual_seed(1)
        perms = torch.from_numpy(grid_relabellings(4, 4))
        truth = torch.randn(2, 16, 3)
        target = truth[:, perms]  # (B, S, V, 3)
        pred = torch.stack([target[0, 5], target[1, 2]])
        loss, index = symmetric_displacement_loss(pred, target, torch.ones(2, 16, dtype=torch.bool))
        assert torch.allclose(loss, torch.zeros(2), atol=1e-12) and index.tolist() == [5, 2]

    def test_against_a_loop_and_padding_ignored(self):
        torch.manual_seed(2)
        pred, target = torch.randn(3, 10, 3), torch.randn(3, 4, 10, 3)
        valid = torch.ones(3, 10, dtype=torch.bool)
        valid[1, 7:] = False
        loss, index = symmetric_displacement_loss(pred, target, valid)
        for b in range(3):
            v = valid[b]
            mses = [float(((pred[b, v] - target[b, s, v]) ** 2).sum(-1).mean()) for s in range(4)]
            assert float(loss[b]) == pytest.approx(min(mses), rel=1e-6) and int(index[b]) == int(np.argmin(mses))

    def test_gradcheck(self):
        torch.manual_seed(3)
        pred = torch.randn(2, 6, 3, dtype=torch.float64, requires_grad=True)
        target = torch.randn(2, 4, 6, 3, dtype=torch.float64)
        valid = torch.ones(2, 6, dtype=torch.bool)
        assert torch.autograd.gradcheck(lambda p: symmetric_displacement_loss(p, target, valid)[0], (pred,))
        symmetric_displacement_loss(pred, target, valid)[0].sum().backward()
        assert pred.grad.abs().sum() > 0


class TestCheckpoints:
    def test_round_trip_and_errors(self, tmp_path):
        model = FamilyDeformNet(FamilyNetConfig(image_size=32, feature_dim=16, hidden_dim=16, decoder_layers=3,
                                                fourier_frequencies=2, family=FAMILY.to_dict()))
        torch.save(family_state(model), tmp_path / "m.pt")
        back = load_family_model(tmp_path / "m.pt", sft.Template.grid(1.0, 1.5, 4, 6))
        for a, b in zip(model.state_dict().values(), back.state_dict().values()):
            assert torch.equal(a, b)
        with pytest.raises(InputError, match="another family.*aspect 1:4.00"):
            load_family_model(tmp_path / "m.pt", sft.Template.grid(1.0, 4.0, 3, 9))
        torch.save({"format": "something"}, tmp_path / "bad.pt")
        with pytest.raises(InputError, match="not a family DeformNet checkpoint"):
            load_family_model(tmp_path / "bad.pt")
        (tmp_path / "junk.pt").write_bytes(b"junk")
        with pytest.raises(InputError, match="not a readable checkpoint"):
            load_family_model(tmp_path / "junk.pt")


@pytest.mark.slow
def test_train_resume_and_predict(tmp_path):
    generate_split(tmp_path / "data", split="train", count=6, image_size=(32, 32), progress=False, workers=1, family=FAMILY,
                   camera_sampling=CAMERA_SAMPLINGS["varied"], seed=0)
    config = FamilyTrainConfig(epochs=2, batch_size=2, val_fraction=0.2)
    first = train_family(tmp_path / "data" / "train", tmp_path / "run", config, net=SMALL_NET, progress=False)
    assert len(first["history"]) == 2 and np.isfinite(first["best_val_error"])
    again = train_family(tmp_path / "data" / "train", tmp_path / "run", FamilyTrainConfig(epochs=3, batch_size=2, val_fraction=0.2),
                         progress=False)
    assert [h["epoch"] for h in again["history"]] == [1, 2, 3]
    separate = train_family(tmp_path / "data" / "train", tmp_path / "run-val", FamilyTrainConfig(epochs=1, batch_size=2),
                            net=SMALL_NET, val_data=tmp_path / "data" / "train", progress=False)
    assert separate["history"][0]["val_placement_error"] > 0
    # fine-tuning for one cloth: a split of one template, from the family checkpoint
    generate_split(tmp_path / "one", split="train", count=4, image_size=(32, 32), progress=False, workers=1,
                   template=sft.Template.grid(1.0, 1.2, 5, 6), seed=1)
    with pytest.raises(InputError, match="needs a family split"):
        train_family(tmp_path / "one" / "train", tmp_path / "run-bad", progress=False)
    tuned = train_family(tmp_path / "one" / "train", tmp_path / "run-tune", FamilyTrainConfig(epochs=1, batch_size=2),
                         init=tmp_path / "run" / "best.pt", progress=False)
    assert np.isfinite(tuned["best_val_error"])
    assert load_family_model(tmp_path / "run-tune" / "last.pt").config.extra["init"].endswith("best.pt")
    model = load_family_model(tmp_path / "run" / "best.pt")
    assert model.config.family == FAMILY.to_dict()
    t = sft.Template.grid(1.0, 1.6, 6, 9)  # a vertex count the family never had
    assert predict_family(model, _observation(t), t).shape == (54, 3)


class TestNetworkChoice:
    def test_each_template_gets_its_network(self, tmp_path, monkeypatch):
        import sft.learned.predict as predict_module

        model = FamilyDeformNet(FamilyNetConfig(image_size=32, feature_dim=16, hidden_dim=16, decoder_layers=3,
                                                fourier_frequencies=2, family=FAMILY.to_dict()))
        torch.save(family_state(model), tmp_path / "family.pt")
        assert predict_module.is_family_checkpoint(tmp_path / "family.pt")
        assert not predict_module.is_family_checkpoint(predict_module.DEFAULT_CHECKPOINT)
        monkeypatch.setattr(predict_module, "DEFAULT_FAMILY_CHECKPOINT", tmp_path / "family.pt")
        assert predict_module.network_for(sft.Template.grid())[0] == "template"
        square = sft.Template.grid(0.3, 0.3, 7, 7, texture="plain")
        assert predict_module.network_for(square) == ("family", tmp_path / "family.pt")
        result = predict_module.estimate_deformnet(_observation(square), square)
        assert result.success and result.info["network"] == "family" and result.vertices.shape == (49, 3)
        # another family: the message says what differs, for each network tried
        long = sft.Template.grid(1.0, 5.0, 3, 11)
        with pytest.raises(InputError, match="made for another template.*another family of cloths"):
            predict_module.network_for(long)
        failed = predict_module.estimate_deformnet(_observation(long), long)
        assert not failed.success and "another family" in failed.message
        # a checkpoint given explicitly decides by its format
        assert predict_module.network_for(square, tmp_path / "family.pt")[0] == "family"
        monkeypatch.setattr(predict_module, "DEFAULT_FAMILY_CHECKPOINT", tmp_path / "none.pt")
        with pytest.raises(InputError, match="no family model"):
            predict_module.network_for(square)


@pytest.mark.slow
def test_a_resumed_family_run_trains_as_an_uninterrupted_one(tmp_path, monkeypatch):
    """Stopped in its second epoch and resumed, a run makes the weights of one never stopped: the
    shuffling's and the colour dropout's random state is restored with the model."""
    import sft.training.family as family_module

    generate_split(tmp_path / "data", split="train", count=6, image_size=(32, 32), progress=False, workers=1, family=FAMILY,
                   camera_sampling=CAMERA_SAMPLINGS["varied"], seed=0)
    config = FamilyTrainConfig(epochs=3, batch_size=2, val_fraction=0.2, rgb_dropout=0.5)
    whole = train_family(tmp_path / "data" / "train", tmp_path / "whole", config, net=SMALL_NET, progress=False)
    validate = family_module._validate
    calls = []

    def stops_in_the_second(*args):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return validate(*args)

    monkeypatch.setattr(family_module, "_validate", stops_in_the_second)
    with pytest.raises(KeyboardInterrupt):
        train_family(tmp_path / "data" / "train", tmp_path / "parts", config, net=SMALL_NET, progress=False)
    monkeypatch.setattr(family_module, "_validate", validate)
    parts = train_family(tmp_path / "data" / "train", tmp_path / "parts", config, net=SMALL_NET, progress=False)
    assert [h["train_loss"] for h in parts["history"]] == [h["train_loss"] for h in whole["history"]]
    a, b = (torch.load(tmp_path / d / "last.pt", weights_only=True)["state_dict"] for d in ("whole", "parts"))
    assert all(torch.equal(a[k], b[k]) for k in a)
