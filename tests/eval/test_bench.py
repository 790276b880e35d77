from __future__ import annotations

import json

import pytest
import torch
from click.testing import CliRunner

import sft
from sft.classical.settings import TemplateSettings
from sft.data import generate_split
from sft.errors import InputError
from sft.result import FitResult
from sft.eval.bench import read_records, run_bench
from sft_cli.main import cli


@sft.register_method("_test_flaky", settings=TemplateSettings)
def _flaky(obs, template, settings):
    if float(obs.depth.max()) > 0 and int(obs.mask.sum()) % 2 == 0:
        raise RuntimeError("boom on even masks")
    return FitResult(vertices=template.verts.clone(), method="_test_flaky")


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench-data")
    template = sft.Template.grid(1.0, 1.4, 6, 8, texture_px_per_unit=32)
    generate_split(out, split="test", template=template, count=4, image_size=(48, 48), workers=1, seed=1, progress=False)
    return out / "test"


def test_end_to_end_and_resume(tiny_data, tmp_path, monkeypatch):
    out = tmp_path / "bench"
    methods = ["template", "rigid-icp", "_test_flaky"]
    summary = run_bench(tiny_data, methods=methods, out=out, limit=3, progress=False)
    for name in ("samples.jsonl", "results.json", "results.csv", "report.md", "fig_mean_error.png", "fig_error_cdf.png",
                 "fig_error_vs_occlusion.png", "fig_renders.png"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    records = read_records(out / "samples.jsonl")
    assert len(records) == 9
    s = summary["methods"]
    assert s["template"]["succeeded"] == 3 and s["rigid-icp"]["succeeded"] == 3
    assert s["_test_flaky"]["failed"] + s["_test_flaky"]["succeeded"] == 3
    for r in records:
        if r["method"] == "_test_flaky" and not r["success"]:
            assert "boom on even masks" in r["error"]
    stat = s["template"]["metrics"]["mean_vertex_error"]
    assert stat["n"] == 3 and stat["mean"] > 0 and stat["p90"] >= stat["median"]
    saved = json.loads((out / "results.json").read_text())
    assert saved["samples"] == 3 and saved["git_revision"] is None or isinstance(saved["git_revision"], str)
    assert "| template |" in (out / "report.md").read_text()
    assert (out / "results.csv").read_text().splitlines()[0].startswith("method,samples,failed")

    # resume: a torn last line is dropped and its pair redone; finished pairs are not run again
    lines = (out / "samples.jsonl").read_text().splitlines()
    (out / "samples.jsonl").write_text("\n".join(lines[:-1]) + "\n" + lines[-1][: len(lines[-1]) // 2])
    calls = []
    import sft.pipeline.registry as registry

    real_fit = registry.fit
    monkeypatch.setattr(registry, "fit", lambda *a, **k: (calls.append(k["method"]), real_fit(*a, **k))[1])
    run_bench(tiny_data, methods=methods, out=out, limit=3, progress=False)
    assert len(calls) == 1
    assert len([r for r in read_records(out / "samples.jsonl")]) == 9


def test_estimates_are_saved(tiny_data, tmp_path):
    out = tmp_path / "b"
    run_bench(tiny_data, methods=["template"], out=out, limit=2, progress=False, hausdorff=False)
    v = torch.from_numpy(__import__("numpy").load(out / "estimates" / "template" / "00001.npy"))
    assert v.shape == (48, 3)


def test_simulator_version(tiny_data, tmp_path, monkeypatch):
    """The results say what the split was made with; data of another MuJoCo than the one
    installed is benchmarked with a warning naming both."""
    import importlib.metadata
    import warnings

    import mujoco

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the split's own version: no warning
        summary = run_bench(tiny_data, methods=["template"], out=tmp_path / "a", limit=1, progress=False, hausdorff=False)
    assert summary["data_versions"]["mujoco"] == mujoco.__version__
    assert json.loads((tmp_path / "a" / "results.json").read_text())["data_versions"]["mujoco"] == mujoco.__version__
    real = importlib.metadata.version
    monkeypatch.setattr(importlib.metadata, "version", lambda name: "0.0.1" if name == "mujoco" else real(name))
    with pytest.warns(UserWarning, match=rf"made with MuJoCo {mujoco.__version__} and this is MuJoCo 0\.0\.1"):
        run_bench(tiny_data, methods=["template"], out=tmp_path / "b", limit=1, progress=False, hausdorff=False)


def test_exception(tiny_data, tmp_path):
    with pytest.raises(ValueError, match=r"unknown method\(s\) \['magic'\]; available: .*rigid-icp"):
        run_bench(tiny_data, methods=["magic"], out=tmp_path / "x", progress=False)
    with pytest.raises(InputError, match="not a dataset split"):
        run_bench(tmp_path, methods=["template"], out=tmp_path / "y", progress=False)


def test_cli(tiny_data, tmp_path):
    res = CliRunner().invoke(cli, ["bench", "--data", str(tiny_data.parent), "--methods", "template", "--limit", "2",
                                   "--no-hausdorff", "--out", str(tmp_path / "c")])
    assert res.exit_code == 0, res.output
    assert "template" in res.output and "mean vertex error" in res.output
    res = CliRunner().invoke(cli, ["bench", "--data", str(tiny_data.parent), "--methods", "nope", "--out", str(tmp_path / "d")])
    assert res.exit_code == 2 and "available:" in res.output
    res = CliRunner().invoke(cli, ["bench", "--protocol", "nope", "--out", str(tmp_path / "e")])
    assert res.exit_code == 2 and "unknown protocol 'nope'; available: paper, folds, plain, square, crumple, crumple-plain, aspect" in res.output


def test_speed_is_recorded(tiny_data, tmp_path):
    """The preset goes to the methods that have it; the others run their defaults; both are recorded."""
    import json

    from sft.pipeline.registry import method_settings

    out = tmp_path / "s"
    summary = run_bench(tiny_data, methods=["template", "hybrid"], out=out, limit=1, progress=False, hausdorff=False,
                        speed="fast")
    assert summary["methods"]["hybrid"]["speed"] == "fast"
    assert summary["methods"]["hybrid"]["settings"] == method_settings("hybrid", speed="fast").to_dict()
    assert summary["methods"]["template"]["speed"] == "default"
    assert summary["methods"]["template"]["settings"] == method_settings("template").to_dict()
    assert json.loads((out / "results.json").read_text())["methods"]["template"]["speed"] == "default"
    with pytest.raises(InputError, match="speed must be one of fast, default, accurate, got 'turbo'"):
        run_bench(tiny_data, methods=["template"], out=out, limit=1, progress=False, speed="turbo")


def test_cli_records_the_speed(tiny_data, tmp_path):
    """`sft bench --speed fast` hands the CLI's resolved settings to run_bench; the preset is still
    recorded, and settings changed by --set are recorded as none of the presets."""
    import json

    out = tmp_path / "f"
    res = CliRunner().invoke(cli, ["bench", "--data", str(tiny_data.parent), "--methods", "hybrid,template", "--limit",
                                   "1", "--no-hausdorff", "--speed", "fast", "--device", "cpu", "--out", str(out)])
    assert res.exit_code == 0, res.output
    methods = json.loads((out / "results.json").read_text())["methods"]
    assert methods["hybrid"]["speed"] == "fast" and methods["template"]["speed"] == "default"
    assert methods["hybrid"]["device"] == "cpu" and methods["template"]["device"] == "cpu"
    res = CliRunner().invoke(cli, ["bench", "--data", str(tiny_data.parent), "--methods", "rigid-icp", "--limit", "1",
                                   "--no-hausdorff", "--set", "rigid-icp:iterations=20", "--out", str(tmp_path / "g")])
    assert res.exit_code == 0, res.output
    assert json.loads((tmp_path / "g" / "results.json").read_text())["methods"]["rigid-icp"]["speed"] is None
