from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import torch

import sft
from sft.data import load_split
from sft.errors import InputError
from sft.learned.checkpoint import load_checkpoint, load_model, save_checkpoint
from sft.learned.losses import DISPLACEMENT_ONLY
from sft.learned.model import DeformNet, DeformNetConfig
from sft.training.train import train_deformnet


def _rest_error(split):
    return float(torch.stack([(split.verts(i) - split.template.verts).norm(dim=-1).mean() for i in range(len(split))]).mean())


def test_learns_a_handful_of_samples(tiny_split, tmp_path):
    result = train_deformnet(tiny_split, tmp_path, epochs=40, batch_size=6, lr=3e-3, weights=DISPLACEMENT_ONLY,
                             val_fraction=0.0, val_data=tiny_split, progress=False)
    final = result["history"][-1]["val_vertex_error"]
    assert final < 0.6 * _rest_error(load_split(tiny_split))
    assert (tmp_path / "best.pt").is_file() and (tmp_path / "loss_curve.png").is_file()
    assert len(json.loads((tmp_path / "history.json").read_text())) == 40


@pytest.mark.slow
def test_overfits_a_handful_of_samples(tiny_split, tmp_path):
    # 300 steps on the same 6 pairs (about 0.06 after 150, 0.064 after 300 here: 17% of the rest error)
    result = train_deformnet(tiny_split, tmp_path, epochs=300, batch_size=6, lr=1e-3, weights=DISPLACEMENT_ONLY,
                             val_fraction=0.0, val_data=tiny_split, progress=False)
    assert result["best_val_vertex_error"] < 0.2 * _rest_error(load_split(tiny_split))


def test_resume_continues_where_it_stopped(tiny_split, tmp_path):
    train_deformnet(tiny_split, tmp_path, epochs=2, batch_size=4, progress=False)
    state = load_checkpoint(tmp_path / "last.pt")
    assert state["epoch"] == 2
    result = train_deformnet(tiny_split, tmp_path, epochs=3, batch_size=4, progress=False)
    assert [h["epoch"] for h in result["history"]] == [1, 2, 3]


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
    result = sft.fit(obs, template, method="deformnet", checkpoint=path)
    assert not result and "(32, 32)" in result.message and "(64, 64)" in result.message


def test_methods_with_a_trained_checkpoint(tiny_split, tmp_path):
    train_deformnet(tiny_split, tmp_path, epochs=2, batch_size=6, progress=False)
    split = load_split(tiny_split)
    obs = split.observation(0)
    net = sft.fit(obs, split.template, method="deformnet", checkpoint=tmp_path / "best.pt")
    assert net and net.vertices.shape == split.template.verts.shape
    hybrid = sft.fit(obs, split.template, method="hybrid", checkpoint=tmp_path / "best.pt", iterations=20)
    assert hybrid and hybrid.info["iterations"] <= (30 if "starts_tried" in hybrid.info else 20)
    missing = sft.fit(obs, split.template, method="deformnet", checkpoint=tmp_path / "nothing.pt")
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


def test_hybrid_falls_back_without_a_network_for_the_template(tiny_split):
    split = load_split(tiny_split)
    result = sft.fit(split.observation(0), split.template, method="hybrid", iterations=10)  # shipped weights: 4 x 6 only
    assert result and "DeformNet unavailable" in result.message and "another template" in result.message


def test_shipped_weights_load_for_the_default_template():
    from sft.learned.predict import DEFAULT_CHECKPOINT

    model = load_model(DEFAULT_CHECKPOINT, sft.Template.grid())
    assert model.config.image_size == (128, 128) and DEFAULT_CHECKPOINT.stat().st_size < 10e6


def test_fine_tune_from_a_checkpoint(tiny_split, tmp_path):
    train_deformnet(tiny_split, tmp_path / "a", epochs=3, batch_size=6, progress=False)
    state = load_checkpoint(tmp_path / "a" / "best.pt")
    result = train_deformnet(tiny_split, tmp_path / "b", epochs=1, batch_size=6, lr=1e-9, init=tmp_path / "a" / "best.pt",
                             progress=False)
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
    result = train_deformnet([tiny_split, tmp_path / "b" / "train"], tmp_path / "run", epochs=1, batch_size=4,
                             val_fraction=0.25, progress=False)
    extra = load_checkpoint(tmp_path / "run" / "last.pt")["config"]["extra"]
    # 25% of each split held out: 2 of 6 and 1 of 4
    assert extra["train_samples"] == 4 + 3 and len(extra["data"]) == 2
    assert (tmp_path / "run" / "placements-1.pt").is_file() and result["history"]
    with pytest.raises(InputError, match="image size"):
        train_deformnet([tiny_split, tmp_path / "c" / "train"], tmp_path / "bad", epochs=1, progress=False)
    other = sft.Template.grid(1.0, 1.4, 5, 8, texture_px_per_unit=32)
    generate_split(tmp_path / "d", split="train", template=other, workers=1, seed=4, count=2, image_size=(32, 32),
                   progress=False)
    with pytest.raises(InputError, match="another template"):
        train_deformnet([tiny_split, tmp_path / "d" / "train"], tmp_path / "bad2", epochs=1, progress=False)


def test_channels_last_holds_after_a_resume(tiny_split, tmp_path, monkeypatch):
    seen = []
    real = DeformNet.forward

    def spy(self, *args, **kwargs):
        if self.training:  # the weights' layout in each training step
            conv = next(p for p in self.parameters() if p.dim() == 4)
            seen.append(conv.is_contiguous(memory_format=torch.channels_last))
        return real(self, *args, **kwargs)

    monkeypatch.setattr(DeformNet, "forward", spy)
    train_deformnet(tiny_split, tmp_path, epochs=1, batch_size=4, channels_last=True, progress=False)
    assert seen and all(seen)
    seen.clear()
    result = train_deformnet(tiny_split, tmp_path, epochs=2, batch_size=4, channels_last=True, progress=False)
    # the resumed run (epoch 2 only) trains the rebuilt model in channels_last as well
    assert [h["epoch"] for h in result["history"]] == [1, 2] and seen and all(seen)


def test_hybrid_start_options(tiny_split):
    split = load_split(tiny_split)
    obs = split.observation(0)
    every = sft.fit(obs, split.template, method="hybrid", iterations=5, starts="all")
    assert every and every.info["starts_tried"] >= 4  # the fallback start, 3 relabelings, flat bases
    # No network for this template: the default start is the rigid fallback's, and it is always refined.
    assert every.info["start"] in every.info["short_scores"] and "rigid-icp" in every.info["short_scores"]
    only = sft.fit(obs, split.template, method="hybrid", iterations=5, starts="network")
    assert only and only.info["start"] == "rigid-icp" and "starts_tried" not in only.info
    bare = sft.fit(obs, split.template, method="hybrid", iterations=5, landmarks=False)
    assert bare and "matches" not in bare.info
    with pytest.raises(ValueError, match="starts must be one of"):
        sft.fit(obs, split.template, method="hybrid", starts="every")
    # a longer final refinement where the other starts were tried, only there: 1.5 x the cap by default
    default = sft.fit(obs, split.template, method="hybrid", iterations=6, starts="all", patience=100)
    assert default.info["iterations"] == 9
    longer = sft.fit(obs, split.template, method="hybrid", iterations=5, starts="all", iterations_after_starts=8,
                     patience=100)
    assert longer.info["iterations"] == 8
    same = sft.fit(obs, split.template, method="hybrid", iterations=5, starts="network", iterations_after_starts=8,
                   patience=100)
    assert same.info["iterations"] == 5
    for bad in (0, 2.5):
        with pytest.raises(ValueError, match="iterations_after_starts must be an integer >= 1 or None"):
            sft.fit(obs, split.template, method="hybrid", iterations_after_starts=bad)


def test_hybrid_classical_start(tiny_split, monkeypatch):
    """``classical_start`` adds the ``arap-icp`` estimate, made from hybrid's own matches, to the starts."""
    import sft.pipeline.hybrid as arap

    split = load_split(tiny_split)
    obs = split.observation(0)
    seen = []
    real = arap.estimate_arap_icp

    def spy(obs, template, **kwargs):
        seen.append(kwargs.get("matches"))
        return real(obs, template, **kwargs)

    monkeypatch.setattr(arap, "estimate_arap_icp", spy)
    plain = sft.fit(obs, split.template, method="hybrid", iterations=3, starts="all")
    assert not seen
    with_arap = sft.fit(obs, split.template, method="hybrid", iterations=3, starts="all", classical_start=True)
    assert len(seen) == 1 and seen[0] is not None and int(seen[0].has_depth.sum()) == with_arap.info["matches"]
    assert with_arap.info["starts_tried"] == plain.info["starts_tried"] + 1
    network_only = sft.fit(obs, split.template, method="hybrid", iterations=3, starts="network", classical_start=True)
    assert len(seen) == 1 and "starts_tried" not in network_only.info  # only where the other starts are tried
