"""Where the refinement runs: the ``device`` settings, ``sft.fit(device=)``, ``--device``, and
(with CUDA only) the same fit on the GPU as on the CPU."""

from __future__ import annotations

from dataclasses import dataclass

import pytest
import torch
from click.testing import CliRunner

import sft
from sft.pipeline.registry import device_of, method_settings, speed_of
from sft.refine.refine import RefineSettings, _history_entry, refine
from sft.settings import Settings, field_paths, resolve_device, with_device

cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
no_cuda = pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")


def test_device_settings_are_checked():
    assert RefineSettings().device == "cpu"
    assert RefineSettings(device="cuda:1").device == "cuda:1"  # settings from a GPU machine load anywhere
    for bad in ("gpu0", "", 3, None):
        with pytest.raises(sft.InputError, match="refine.device must be a torch device"):
            RefineSettings(device=bad)
    assert resolve_device("x", "cpu") == torch.device("cpu")
    with pytest.raises(sft.InputError, match="x must be a torch device"):
        resolve_device("x", "tpu")


@no_cuda
def test_a_missing_gpu_is_an_input_error(setup):
    t, truth, obs = setup
    with pytest.raises(sft.InputError, match="torch sees no CUDA device"):
        refine(obs, t, truth, RefineSettings(iterations=1, device="cuda"))
    with pytest.raises(sft.InputError, match="device is 'cuda', but torch sees no CUDA device"):
        sft.fit(obs, t, method="template", device="cuda")
    from sft_cli.main import cli

    res = CliRunner().invoke(cli, ["fit", "--example", "towel", "--method", "hybrid", "--device", "cuda", "--out", "x"])
    assert res.exit_code == 2 and "--device is 'cuda', but torch sees no CUDA device" in res.output


def test_with_device_sets_every_device_field():
    hybrid = method_settings("hybrid")
    assert field_paths(hybrid, "device") == ("refine.device",)
    moved = with_device(hybrid, "cuda")
    assert moved.refine.device == "cuda" and moved.replace(refine=hybrid.refine) == hybrid
    assert device_of(moved) == "cuda" and device_of(hybrid) == "cpu"
    rigid = method_settings("rigid-icp")
    assert field_paths(rigid, "device") == () and with_device(rigid, "cuda") == rigid and device_of(rigid) == "cpu"
    # a preset run on another device is still that preset
    assert speed_of("hybrid", with_device(method_settings("hybrid", speed="fast"), "cuda")) == "fast"

    @dataclass(frozen=True)
    class Two(Settings):
        a: RefineSettings = RefineSettings()
        b: RefineSettings = RefineSettings()

    assert field_paths(Two(), "device") == ("a.device", "b.device")
    assert with_device(Two(), "cuda") == Two(RefineSettings(device="cuda"), RefineSettings(device="cuda"))
    with pytest.raises(sft.InputError, match="device fields disagree"):
        device_of(Two(b=RefineSettings(device="cuda")))


def test_cpu_named_explicitly_is_the_default(setup):
    t, truth, obs = setup
    start = t.verts + torch.tensor([0.0, 0.0, 0.25])
    a = refine(obs, t, start, RefineSettings(iterations=8, optimizer="lbfgs"))
    b = refine(obs, t, start, RefineSettings(iterations=8, optimizer="lbfgs", device="cpu"))
    assert a.vertices.device.type == "cpu" and torch.equal(a.vertices, b.vertices)
    assert a.history == b.history and len(a.history) == 3  # two phases of 5 and the value at the end
    result = sft.fit(obs, t, method="optimize", settings={"refine": {"iterations": 2}}, device="cpu")
    assert result.info["device"] == "cpu" and result.settings["refine"]["device"] == "cpu"


def test_history_entry_is_every_term_as_a_float():
    total = torch.tensor(1.25)
    terms = {"rgb": torch.tensor(0.5), "depth": torch.tensor(0.75, dtype=torch.float64)}
    assert _history_entry(total, terms) == {"total": 1.25, "rgb": 0.5, "depth": 0.75}


@cuda
def test_refine_on_the_gpu_matches_the_cpu(setup):
    t, truth, obs = setup
    start = t.verts + torch.tensor([0.0, 0.0, 0.25])
    for optimizer in ("adam", "lbfgs"):
        s = RefineSettings(iterations=20, optimizer=optimizer, weights="wide", flow_every=5)
        cpu = refine(obs, t, start, s)
        gpu = refine(obs, t, start, s.replace(device="cuda"))
        assert gpu.vertices.device.type == "cpu"
        err_cpu = float((cpu.vertices - truth).norm(dim=-1).mean())
        err_gpu = float((gpu.vertices - truth).norm(dim=-1).mean())
        assert abs(err_gpu - err_cpu) < 0.1 * err_cpu + 1e-3, (optimizer, err_cpu, err_gpu)
        assert torch.allclose(gpu.vertices, cpu.vertices, atol=0.02)


@cuda
def test_hybrid_on_the_gpu():
    obs = sft.Observation.load(sft.example_path("towel"))
    cpu = sft.fit(obs, method="hybrid")
    gpu = sft.fit(obs, method="hybrid", device="cuda")
    assert gpu.info["device"] == "cuda" and gpu.vertices.device.type == "cpu"
    assert torch.allclose(gpu.vertices, cpu.vertices, atol=0.02)


@cuda
def test_refine_batch_on_the_gpu_matches_alone(setup):
    """The batched starts' L-BFGS threads step CUDA tensors; each start ends as it does alone on the GPU."""
    from sft.refine import refine_batch

    t, truth, obs = setup
    starts = [truth + torch.tensor([0.05, -0.04, 0.02]), t.verts + torch.tensor([0.0, 0.0, 0.25])]
    s = RefineSettings(iterations=12, optimizer="lbfgs", precondition=0.5, device="cuda")
    batch = refine_batch(obs, t, starts, s)
    for start, together in zip(starts, batch):
        alone = refine(obs, t, start, s)
        assert together.vertices.device.type == "cpu"
        assert torch.allclose(together.vertices, alone.vertices, atol=1e-3)
