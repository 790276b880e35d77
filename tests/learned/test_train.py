from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import pytest
import torch

import sft
from sft.data import load_split
from sft.errors import InputError
from sft.learned.checkpoint import load_checkpoint, load_model, save_checkpoint
from sft.learned.losses import DISPLACEMENT_ONLY, DeformLossWeights
from sft.learned.model import DeformNet, DeformNetConfig
from sft.training.train import (
    TrainConfig,
    _datasets,
    _evaluate,
    _hold_out,
    _load_splits,
    _loader,
    _optimizer,
    _predict,
    _save_epoch,
    _train_epoch,
    _with_depth_normals,
    train_deformnet,
)


def _rest_error(split):
    return float(torch.stack([(split.verts(i) - split.template.verts).norm(dim=-1).mean() for i in range(len(split))]).mean())


def test_learns_a_handful_of_samples(tiny_split, tmp_path):
    config = TrainConfig(epochs=40, batch_size=6, lr=3e-3, weights=DISPLACEMENT_ONLY, val_fraction=0.0)
    result = train_deformnet(tiny_split, tmp_path, config, val_data=tiny_split, progress=False)
    final = result["history"][-1]["val_vertex_error"]
    assert final < 0.6 * _rest_error(load_split(tiny_split))
    assert (tmp_path / "best.pt").is_file() and (tmp_path / "loss_curve.png").is_file()
    assert len(json.loads((tmp_path / "history.json").read_text())) == 40


@pytest.mark.slow
def test_overfits_a_handful_of_samples(tiny_split, tmp_path):
    # 300 steps on the same 6 pairs, validated on the same 6
    config = TrainConfig(epochs=300, batch_size=6, lr=1e-3, weights=DISPLACEMENT_ONLY, val_fraction=0.0)
    result = train_deformnet(tiny_split, tmp_path, config, val_data=tiny_split, progress=False)
    assert result["best_val_vertex_error"] < 0.2 * _rest_error(load_split(tiny_split))


def test_resume_continues_where_it_stopped(tiny_split, tmp_path):
    train_deformnet(tiny_split, tmp_path, TrainConfig(epochs=2, batch_size=4), progress=False)
    state = load_checkpoint(tmp_path / "last.pt")
    assert state["epoch"] == 2
    config = TrainConfig(epochs=3, batch_size=4)
    result = train_deformnet(tiny_split, tmp_path, config, progress=False)
    assert [h["epoch"] for h in result["history"]] == [1, 2, 3]
    # Each checkpoint carries the settings of the run that wrote it, and they load back.
    assert TrainConfig.from_dict(load_checkpoint(tmp_path / "last.pt")["train_config"]) == config
    with pytest.raises(InputError, match="a run with other settings"):
        train_deformnet(tiny_split, tmp_path, TrainConfig(epochs=4, encoder="resnet18-half"), progress=False)


def test_a_resumed_run_trains_as_an_uninterrupted_one(tiny_split, tmp_path, monkeypatch):
    """Stopped during its second epoch and resumed, a run makes the weights of one never stopped:
    the shuffling's and the normals-from-depth draws' random states are restored with the model."""
    import sft.training.train as train_module

    config = TrainConfig(epochs=3, batch_size=2, depth_normals=0.5)
    whole = train_deformnet(tiny_split, tmp_path / "whole", config, progress=False)
    epoch = train_module._train_epoch
    calls = []

    def stops_in_the_second(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return epoch(*args, **kwargs)

    monkeypatch.setattr(train_module, "_train_epoch", stops_in_the_second)
    with pytest.raises(KeyboardInterrupt):
        train_deformnet(tiny_split, tmp_path / "parts", config, progress=False)
    monkeypatch.setattr(train_module, "_train_epoch", epoch)
    assert load_checkpoint(tmp_path / "parts" / "last.pt")["epoch"] == 1
    parts = train_deformnet(tiny_split, tmp_path / "parts", config, progress=False)
    assert [h["train_total"] for h in parts["history"]] == [h["train_total"] for h in whole["history"]]
    a, b = (load_checkpoint(tmp_path / d / "last.pt")["state_dict"] for d in ("whole", "parts"))
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_checkpoint_round_trip_and_template_check(tiny_split, tmp_path):
    template = load_split(tiny_split).template
    net = DeformNet(DeformNetConfig(num_verts=template.num_verts, image_size=(32, 32)), template.uvs)
    torch.nn.init.normal_(net.head.weight)
    path = save_checkpoint(tmp_path / "m.pt", net, template)
    loaded = load_model(path, template)
    x = (torch.rand(1, 3, 32, 32), torch.rand(1, 1, 32, 32), torch.rand(1, 3, 32, 32))
    net.eval()
    torch.testing.assert_close(loaded(*x), net(*x), rtol=0, atol=0)
    with pytest.raises(InputError, match="another template.*num_verts"):
        load_model(path, sft.Template.grid(1.0, 1.4, 7, 8))
    with pytest.raises(InputError, match="another template.*size"):
        load_model(path, sft.Template.grid(2.0, 2.8, 6, 8))


def test_bad_checkpoint_files(tmp_path):
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match="not a readable checkpoint"):
        load_checkpoint(tmp_path / "junk.pt")
    torch.save({"format": "something-else"}, tmp_path / "other.pt")
    with pytest.raises(InputError, match="not an sft DeformNet checkpoint"):
        load_checkpoint(tmp_path / "other.pt")
    torch.save({"format": "sft-deformnet", "version": 0}, tmp_path / "old.pt")
    with pytest.raises(InputError, match="version 0"):
        load_checkpoint(tmp_path / "old.pt")
    with pytest.raises(InputError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "missing.pt")


def test_image_size_mismatch(tiny_split, tmp_path):
    template = load_split(tiny_split).template
    net = DeformNet(DeformNetConfig(num_verts=template.num_verts, image_size=(64, 64)), template.uvs)
    path = save_checkpoint(tmp_path / "m.pt", net, template)
    obs = load_split(tiny_split).observation(0)
    result = sft.fit(obs, template, method="deformnet", settings={"checkpoint": str(path)})
    assert not result and "(32, 32)" in result.message and "(64, 64)" in result.message


def test_methods_with_a_trained_checkpoint(tiny_split, tmp_path):
    train_deformnet(tiny_split, tmp_path, TrainConfig(epochs=2, batch_size=6), progress=False)
    split = load_split(tiny_split)
    obs = split.observation(0)
    net = sft.fit(obs, split.template, method="deformnet", settings={"checkpoint": str(tmp_path / "best.pt")})
    assert net and net.vertices.shape == split.template.verts.shape
    hybrid = sft.fit(obs, split.template, method="hybrid",
                     settings={"network": {"checkpoint": str(tmp_path / "best.pt")}, "refine": {"iterations": 20}})
    assert hybrid and hybrid.info["iterations"] <= (30 if "starts_tried" in hybrid.info else 20)
    missing = sft.fit(obs, split.template, method="deformnet", settings={"checkpoint": str(tmp_path / "nothing.pt")})
    assert not missing and "no DeformNet weights" in missing.message


@pytest.mark.slow
def test_ddp_two_processes_on_cpu(tiny_split, tmp_path):
    """Two gloo processes through torchrun: one training step each epoch, a checkpoint from rank 0."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--standalone",
           "-m", "sft_cli.main", "train", "--data", str(tiny_split), "--out", str(tmp_path / "ddp"), "--epochs", "1",
           "--batch-size", "2"]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    state = load_checkpoint(tmp_path / "ddp" / "last.pt")
    assert state["epoch"] == 1 and not any(k.startswith("module.") for k in state["state_dict"])


def test_exported_half_precision_weights(tiny_split, tmp_path):
    from sft.learned.checkpoint import export_weights

    template = load_split(tiny_split).template
    net = DeformNet(DeformNetConfig(num_verts=template.num_verts, image_size=(32, 32)), template.uvs)
    torch.nn.init.normal_(net.head.weight, std=0.01)
    full = save_checkpoint(tmp_path / "full.pt", net, template)
    half = export_weights(full, tmp_path / "half.pt")
    assert half.stat().st_size < 0.6 * full.stat().st_size
    x = (torch.rand(1, 3, 32, 32), torch.rand(1, 1, 32, 32), torch.rand(1, 3, 32, 32))
    torch.testing.assert_close(load_model(half, template)(*x), net.eval()(*x), rtol=1e-2, atol=1e-3)


def test_exported_int8_weights(tiny_split, tmp_path):
    """int8 export: each weight of two or more dimensions within half a step of its channel's
    scale (max |w| / 127) of the float32 one, smaller than float16, the model's output close;
    an unknown precision and an int8 weight without its scale are refused."""
    from sft.learned.checkpoint import export_weights, float_weights, read_checkpoint_file

    template = load_split(tiny_split).template
    net = DeformNet(DeformNetConfig(num_verts=template.num_verts, image_size=(32, 32)), template.uvs)
    torch.nn.init.normal_(net.head.weight, std=0.01)
    full = save_checkpoint(tmp_path / "full.pt", net, template)
    half = export_weights(full, tmp_path / "half.pt")
    small = export_weights(full, tmp_path / "int8.pt", precision="int8")
    assert small.stat().st_size < 0.7 * half.stat().st_size
    stored = read_checkpoint_file(small)
    weights = float_weights(stored)
    quantised = 0
    for k, v in net.state_dict().items():
        if v.is_floating_point() and v.ndim >= 2:
            quantised += 1
            assert stored["state_dict"][k].dtype == torch.int8
            for c in range(v.shape[0]):  # channel by channel, the obvious way
                step = float(v[c].abs().max()) / 127
                assert float((weights[k][c] - v[c]).abs().max()) <= 0.5 * step + 1e-7
        elif v.is_floating_point():
            torch.testing.assert_close(weights[k], v.half().float())
    assert quantised > 5
    x = (torch.rand(1, 3, 32, 32), torch.rand(1, 1, 32, 32), torch.rand(1, 3, 32, 32))
    torch.testing.assert_close(load_model(small, template)(*x), net.eval()(*x), rtol=5e-2, atol=5e-3)
    with pytest.raises(InputError, match="precision must be one of"):
        export_weights(full, tmp_path / "x.pt", precision="int4")
    assert not (tmp_path / "x.pt").exists()
    del stored["int8_scales"][next(iter(stored["int8_scales"]))]
    torch.save(stored, tmp_path / "broken.pt")
    with pytest.raises(InputError, match="do not fit the model"):
        load_model(tmp_path / "broken.pt", template)


def test_shipped_weights_load_for_the_default_template():
    from sft.learned.predict import DEFAULT_CHECKPOINT

    model = load_model(DEFAULT_CHECKPOINT, sft.Template.grid())
    assert model.config.image_size == (128, 128) and DEFAULT_CHECKPOINT.stat().st_size < 10e6


def test_fine_tune_from_a_checkpoint(tiny_split, tmp_path):
    train_deformnet(tiny_split, tmp_path / "a", TrainConfig(epochs=3, batch_size=6), progress=False)
    state = load_checkpoint(tmp_path / "a" / "best.pt")
    result = train_deformnet(tiny_split, tmp_path / "b", TrainConfig(epochs=1, batch_size=6, lr=1e-9),
                             init=tmp_path / "a" / "best.pt", progress=False)
    # with a vanishing step the fine-tuned model starts (and stays) where the first run ended
    assert abs(result["history"][0]["val_vertex_error"] - state["history"][-1]["val_vertex_error"]) < 0.05
    assert load_checkpoint(tmp_path / "b" / "last.pt")["config"]["extra"]["init"].endswith("best.pt")


def test_trains_on_several_splits(tiny_split, tmp_path):
    from sft.data import generate_split

    template = load_split(tiny_split).template
    generate_split(tmp_path / "b", split="train", template=template, workers=1, seed=4, count=4, image_size=(32, 32),
                   progress=False)
    generate_split(tmp_path / "c", split="train", template=template, workers=1, seed=4, count=2, image_size=(24, 24),
                   progress=False)
    result = train_deformnet([tiny_split, tmp_path / "b" / "train"], tmp_path / "run",
                             TrainConfig(epochs=1, batch_size=4, val_fraction=0.25), progress=False)
    extra = load_checkpoint(tmp_path / "run" / "last.pt")["config"]["extra"]
    # 25% of each split held out: 2 of 6 and 1 of 4
    assert extra["train_samples"] == 4 + 3 and len(extra["data"]) == 2
    assert (tmp_path / "run" / "placements-1.pt").is_file() and result["history"]
    with pytest.raises(InputError, match="image size"):
        train_deformnet([tiny_split, tmp_path / "c" / "train"], tmp_path / "bad", TrainConfig(epochs=1), progress=False)
    other = sft.Template.grid(1.0, 1.4, 5, 8, texture_px_per_unit=32)
    generate_split(tmp_path / "d", split="train", template=other, workers=1, seed=4, count=2, image_size=(32, 32),
                   progress=False)
    with pytest.raises(InputError, match="another template"):
        train_deformnet([tiny_split, tmp_path / "d" / "train"], tmp_path / "bad2", TrainConfig(epochs=1), progress=False)


def test_channels_last_holds_after_a_resume(tiny_split, tmp_path, monkeypatch):
    seen = []
    real = DeformNet.forward

    def spy(self, *args, **kwargs):
        if self.training:  # the weights' layout in each training step
            conv = next(p for p in self.parameters() if p.dim() == 4)
            seen.append(conv.is_contiguous(memory_format=torch.channels_last))
        return real(self, *args, **kwargs)

    monkeypatch.setattr(DeformNet, "forward", spy)
    train_deformnet(tiny_split, tmp_path, TrainConfig(epochs=1, batch_size=4), channels_last=True, progress=False)
    assert seen and all(seen)
    seen.clear()
    result = train_deformnet(tiny_split, tmp_path, TrainConfig(epochs=2, batch_size=4), channels_last=True, progress=False)
    # the resumed run (epoch 2 only) trains the rebuilt model in channels_last as well
    assert [h["epoch"] for h in result["history"]] == [1, 2] and seen and all(seen)


# --------------------------------------------------------------------------- TrainConfig
def test_train_config_round_trip():
    config = TrainConfig(epochs=3, encoder="resnet18-half", modalities=["depth", "normals"], batch_size=5, lr=2e-4,
                         weights=DeformLossWeights(1.0, 0.5, 10.0, 0.0), use_fourier=False, val_fraction=0.2,
                         max_samples=7, seed=4, relative_to="rest", bf16=True, depth_normals=0.25)
    text = json.dumps(config.to_dict())
    back = TrainConfig.from_dict(json.loads(text))
    assert back == config and json.dumps(back.to_dict()) == text
    assert back.modalities == ("depth", "normals") and back.weights == DeformLossWeights(1.0, 0.5, 10.0, 0.0)
    assert TrainConfig.from_dict({}) == TrainConfig() and TrainConfig.from_dict({"epochs": 2}).epochs == 2


def test_train_config_unknown_key():
    with pytest.raises(InputError, match=r"unknown setting\(s\) learning_rate, warmup for TrainConfig; valid: epochs, encoder"):
        TrainConfig.from_dict({"epochs": 2, "learning_rate": 1e-3, "warmup": 1})
    with pytest.raises(InputError, match=r"unknown setting\(s\) weights.chamfer for DeformLossWeights; valid: weights.displacement"):
        TrainConfig.from_dict({"weights": {"displacement": 1.0, "chamfer": 2.0}})
    with pytest.raises(InputError, match="TrainConfig: expected an object of settings, got list"):
        TrainConfig.from_dict([("epochs", 2)])


@pytest.mark.parametrize("change, message", [
    ({"epochs": 0}, "epochs must be an integer >= 1, got 0"),
    ({"epochs": 2.5}, "epochs must be an integer >= 1, got 2.5"),
    ({"batch_size": -1}, "batch_size must be an integer >= 1, got -1"),
    ({"seed": True}, "seed must be an integer >= 0, got True"),
    ({"max_samples": 0}, "max_samples must be an integer >= 1, got 0"),
    ({"lr": 0.0}, "lr must be a finite number > 0, got 0.0"),
    ({"lr": float("nan")}, "lr must be a finite number, got nan"),
    ({"lr": "1e-3"}, "lr must be a finite number, got '1e-3'"),
    ({"val_fraction": 1.0}, r"val_fraction must be a number in \[0, 1\), got 1.0"),
    ({"encoder": "vgg"}, r"encoder must be one of \{'small', 'resnet18', 'resnet18-half'\}, got 'vgg'"),
    ({"relative_to": "world"}, r"relative_to must be one of \{'placement', 'rest'\}, got 'world'"),
    ({"modalities": ("rgb", "ir")}, r"modalities must be a non-empty subset of \('rgb', 'depth', 'normals'\), got \('rgb', 'ir'\)"),
    ({"modalities": ()}, "modalities must be a non-empty subset"),
    ({"modalities": "rgb"}, "modalities must be a sequence of names"),
    ({"weights": {"displacement": 1.0}}, "weights must be a DeformLossWeights, got dict"),
    ({"weights": DeformLossWeights(1.0, -0.3, 1000.0, 0.0)}, "weights.normal must be a finite number >= 0, got -0.3"),
    ({"bf16": "yes"}, "bf16 must be True or False, got 'yes'"),
    ({"depth_normals": 1.5}, r"depth_normals must be a number in \[0, 1\], got 1.5"),
    ({"depth_normals": -0.1}, r"depth_normals must be a number in \[0, 1\], got -0.1"),
    ({"depth_normals": "half"}, "depth_normals must be a finite number, got 'half'"),
])
def test_train_config_bad_values(change, message):
    with pytest.raises(InputError, match="TrainConfig." + message):
        TrainConfig(**change)


def test_train_deformnet_wants_a_train_config(tmp_path):
    with pytest.raises(TypeError, match="config must be a TrainConfig or None, got dict"):
        train_deformnet(tmp_path, tmp_path, {"epochs": 1})


# --------------------------------------------------------------------------- training phases
def _sets(tiny_split, tmp_path, val_fraction=0.34):
    """The tiny split's first four samples to train on and last two to validate on, placed at rest."""
    splits, _ = _load_splits([tiny_split])
    train_parts, val_parts = _hold_out([tiny_split], splits, TrainConfig(val_fraction=val_fraction), separate_val=False)
    train_set, val_set = _datasets(splits, train_parts, val_parts, None, splits[0].template, "rest", tmp_path, world=1,
                                   rank=0, progress=False)
    return splits[0].template, train_set, val_set


def _model(template, seed=0):
    torch.manual_seed(seed)
    return DeformNet(DeformNetConfig(num_verts=template.num_verts, image_size=(32, 32), relative_to="rest"), template.uvs)


def test_hold_out(tiny_split):
    splits, _ = _load_splits([tiny_split])
    assert _hold_out([tiny_split], splits, TrainConfig(val_fraction=0.34), separate_val=False) == ([[0, 1, 2, 3]], [[4, 5]])
    # at least one sample held out, of the first max_samples
    assert _hold_out([tiny_split], splits, TrainConfig(max_samples=3), separate_val=False) == ([[0, 1]], [[2]])
    assert _hold_out([tiny_split], splits, TrainConfig(), separate_val=True) == ([[0, 1, 2, 3, 4, 5]], [[]])
    with pytest.raises(InputError, match="only 1 finished samples; at least 2 are needed"):
        _hold_out([tiny_split], splits, TrainConfig(max_samples=1), separate_val=False)


def test_datasets_and_loader(tiny_split, tmp_path):
    template, train_set, val_set = _sets(tiny_split, tmp_path)
    assert (len(train_set), len(val_set)) == (4, 2)
    item = val_set[1]
    assert int(item["index"]) == 5 and torch.equal(item["placed"], template.verts) and torch.equal(item["rot"], torch.eye(3))

    def sizes(dataset, batch_size, shuffle):
        loader = _loader(dataset, batch_size=batch_size, shuffle=shuffle, sampler=None,
                         generator=torch.Generator().manual_seed(0), world=1, epoch=0)
        return [len(b["verts"]) for b in loader]

    assert sizes(train_set, 3, True) == [3]  # the last partial batch is dropped in training ...
    assert sizes(train_set, 8, True) == [4]  # ... unless it is the only one
    assert sizes(train_set, 3, False) == [3, 1]  # evaluation sees every sample


def test_predict_turns_and_adds_the_displacement():
    class Constant(torch.nn.Module):
        def forward(self, rgb, depth, normals):
            return torch.tensor([1.0, 2.0, 3.0]).expand(len(rgb), 4, 3)

    quarter = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # 90 degrees about z
    batch = {"rgb": torch.rand(2, 3, 8, 8), "depth": torch.rand(2, 1, 8, 8), "normals": torch.rand(2, 3, 8, 8),
             "placed": torch.randn(2, 4, 3), "rot": torch.stack([torch.eye(3), quarter])}
    expected = batch["placed"] + torch.tensor([[[1.0, 2.0, 3.0]], [[-2.0, 1.0, 3.0]]])
    for channels_last in (False, True):
        pred = _predict(Constant(), batch, torch.device("cpu"), channels_last=channels_last)
        torch.testing.assert_close(pred, expected, rtol=0, atol=1e-6)


def test_optimizer_cosine_schedule():
    model = torch.nn.Linear(2, 2)
    opt, sched = _optimizer(model, TrainConfig(epochs=4, lr=0.1))
    lrs = [opt.param_groups[0]["lr"]]
    for _ in range(5):
        opt.step()  # no gradients: nothing moves; the schedule expects a step first
        sched.step()
        lrs.append(opt.param_groups[0]["lr"])
    assert lrs == pytest.approx([0.1, 0.1 * (1 + 0.5**0.5) / 2, 0.05, 0.1 * (1 - 0.5**0.5) / 2, 0.0, 0.0], abs=1e-12)
    assert opt.param_groups[0]["weight_decay"] == 1e-4


def test_train_epoch_changes_the_weights(tiny_split, tmp_path):
    template, train_set, _ = _sets(tiny_split, tmp_path)
    model = _model(template)
    opt, _ = _optimizer(model, TrainConfig(epochs=1))
    before = [p.detach().clone() for p in model.parameters()]
    loader = _loader(train_set, batch_size=2, shuffle=True, sampler=None, generator=torch.Generator().manual_seed(0),
                     world=1, epoch=0)
    seen = []
    dev = torch.device("cpu")
    losses, count = _train_epoch(model, loader, opt, lambda b: _predict(model, b, dev), template.faces, template.uvs,
                                 template.verts, DISPLACEMENT_ONLY, report=seen.append)
    assert count == 4 and model.training
    assert set(losses) >= {"total", "displacement"} and all(math.isfinite(v) for v in losses.values())
    assert losses["total"] > 0 and len(seen) == 2 and seen[-1] == pytest.approx(losses["total"])
    assert any(not torch.equal(a, b) for a, b in zip(before, model.parameters()))


def test_evaluate_against_a_direct_computation(tiny_split, tmp_path):
    template, _, val_set = _sets(tiny_split, tmp_path)
    model = _model(template, seed=1)
    loader = _loader(val_set, batch_size=4, shuffle=False, sampler=None, generator=torch.Generator(), world=1, epoch=0)
    got = _evaluate(model, loader, lambda b: _predict(model, b, torch.device("cpu")))
    assert not model.training
    errors = []
    with torch.no_grad():
        for k in range(len(val_set)):  # one sample at a time, placed at rest: verts + displacement
            item = val_set[k]
            disp = model(item["rgb"][None], item["depth"][None], item["normals"][None])[0]
            errors.append(float((template.verts + disp - item["verts"]).norm(dim=-1).mean()))
    assert got == pytest.approx(sum(errors) / len(errors), rel=1e-5)


def test_save_epoch_writes_what_a_resume_needs(tiny_split, tmp_path):
    template = load_split(tiny_split).template
    model = _model(template)
    config = TrainConfig(epochs=2, lr=1e-4)
    opt, sched = _optimizer(model, config)
    history = [{"epoch": 1, "train_total": 2.0, "val_vertex_error": 0.5}]
    _save_epoch(tmp_path, model, template, history, opt, sched, config, best=True)
    history.append({"epoch": 2, "train_total": 1.0, "val_vertex_error": 0.7})
    _save_epoch(tmp_path, model, template, history, opt, sched, config, best=False)
    best, last = load_checkpoint(tmp_path / "best.pt"), load_checkpoint(tmp_path / "last.pt")
    assert best["epoch"] == 1 and last["epoch"] == 2 and "optimizer" in last and "optimizer" not in best
    assert TrainConfig.from_dict(best["train_config"]) == config == TrainConfig.from_dict(last["train_config"])
    assert json.loads((tmp_path / "history.json").read_text()) == history
    assert (tmp_path / "loss_curve.png").is_file()


# --------------------------------------------------------------------------- normals from depth
def test_with_depth_normals_replaces_the_drawn_pairs(tiny_split, tmp_path):
    from sft.camera import Camera
    from sft.observation import normals_from_depth

    _, train_set, _ = _sets(tiny_split, tmp_path)
    batch = next(iter(_loader(train_set, batch_size=4, shuffle=False, sampler=None, generator=torch.Generator(),
                              world=1, epoch=0)))
    h, w = batch["depth"].shape[-2:]
    from_depth = normals_from_depth(batch["depth"], Camera(batch["intrinsics"].float(), None, width=w, height=h))
    # the renderer's face normals are not what the depth gives (else the option would change nothing)
    assert not torch.allclose(from_depth, batch["normals"], atol=1e-3)
    assert _with_depth_normals(batch, 0.0, torch.Generator()) is batch
    every = _with_depth_normals(batch, 1.0, torch.Generator())
    assert torch.allclose(every["normals"], from_depth, atol=1e-6) and every["depth"] is batch["depth"]
    assert torch.equal(batch["normals"], next(iter(_loader(train_set, batch_size=4, shuffle=False, sampler=None,
                                                           generator=torch.Generator(), world=1, epoch=0)))["normals"])
    draws = torch.rand(4, generator=torch.Generator().manual_seed(5)) < 0.5
    some = _with_depth_normals(batch, 0.5, torch.Generator().manual_seed(5))
    assert draws.any() and not draws.all()  # the seed draws some pairs and not others
    for k in range(4):  # each pair drawn has normals from depth, the others keep theirs
        want = from_depth[k] if draws[k] else batch["normals"][k]
        assert torch.allclose(some["normals"][k], want, atol=1e-6)


def test_training_with_depth_normals_validates_both(tiny_split, tmp_path):
    config = TrainConfig(epochs=2, batch_size=4, depth_normals=0.5)
    result = train_deformnet(tiny_split, tmp_path, config, progress=False)
    for h in result["history"]:
        assert h["val_score"] == pytest.approx(0.5 * h["val_vertex_error"] + 0.5 * h["val_vertex_error_depth_normals"])
        assert h["val_vertex_error_depth_normals"] != h["val_vertex_error"]
    assert result["best_val_vertex_error"] == min(h["val_score"] for h in result["history"])
    assert load_checkpoint(tmp_path / "best.pt")["train_config"]["depth_normals"] == 0.5
    plain = train_deformnet(tiny_split, tmp_path / "plain", TrainConfig(epochs=1, batch_size=4), progress=False)
    assert "val_score" not in plain["history"][0] and "val_vertex_error_depth_normals" not in plain["history"][0]


def test_predict_with_normals_from_depth(tiny_split, tmp_path):
    from dataclasses import replace

    from sft.learned.predict import DeformNetSettings, estimate_deformnet, predict
    from sft.observation import normals_from_depth

    train_deformnet(tiny_split, tmp_path, TrainConfig(epochs=1, batch_size=6), progress=False)
    split = load_split(tiny_split)
    obs, ckpt = split.observation(0), tmp_path / "best.pt"
    recomputed = replace(obs, normals=normals_from_depth(obs.depth[None], obs.camera)[0])
    got = predict(obs, split.template, checkpoint=ckpt, normals="depth")
    assert torch.allclose(got, predict(recomputed, split.template, checkpoint=ckpt), atol=1e-6)
    assert not torch.equal(got, predict(obs, split.template, checkpoint=ckpt))  # the input changed
    fit = estimate_deformnet(obs, split.template, DeformNetSettings(checkpoint=str(ckpt), normals="depth"))
    assert torch.allclose(fit.vertices, got, atol=1e-6)
    with pytest.raises(InputError, match=r"network.normals must be one of \('given', 'depth'\), got 'exact'"):
        DeformNetSettings(normals="exact")
    with pytest.raises(InputError, match=r"normals must be one of \('given', 'depth'\), got 'face'"):
        predict(obs, split.template, checkpoint=ckpt, normals="face")
