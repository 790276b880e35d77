from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import torch
from click.testing import CliRunner

import sft
from sft_cli.main import cli


@pytest.fixture
def mesh_and_camera(tmp_path, small_template, oblique_camera):
    v = small_template.verts.clone()
    v[:, 2] = 0.2 * torch.cos(1.5 * v[:, 1])
    mesh = small_template.save(tmp_path / "cloth.obj", verts=v)
    camera = oblique_camera.save(tmp_path / "camera.json", extra={"depth_scale": 1000.0})
    return mesh, camera


def test_version_and_help():
    runner = CliRunner()
    assert runner.invoke(cli, ["--version"]).output.strip() == f"sft, version {sft.__version__}"
    out = runner.invoke(cli, ["--help"]).output
    assert "fit" in out and "render" in out


def test_render_then_fit(tmp_path, mesh_and_camera):
    mesh, camera = mesh_and_camera
    runner = CliRunner()
    res = runner.invoke(cli, ["render", str(mesh), "--camera", str(camera), "--out", str(tmp_path / "obs")])
    assert res.exit_code == 0, res.output
    assert {p.name for p in (tmp_path / "obs").iterdir()} >= {"rgb.png", "depth.png", "normals.png", "mask.png", "camera.json"}
    # Make the observation carry its truth so that fit reports an error.
    sft.Template.load(mesh).save(tmp_path / "obs" / "gt_mesh.obj")
    res = runner.invoke(cli, ["fit", str(tmp_path / "obs"), "--template", str(mesh), "--out", str(tmp_path / "fit")])
    assert res.exit_code == 0, res.output
    record = json.loads((tmp_path / "fit" / "result.json").read_text())
    assert record["method"] == "hybrid" and record["success"] is True  # the default method
    # gt_mesh.obj in the folder makes fit report the error
    assert 0.0 < record["mean_vertex_error"] < 1.0
    back = sft.Template.load(tmp_path / "fit" / "mesh.obj")
    assert back.verts.shape == (35, 3)
    assert (tmp_path / "fit" / "comparison.png").stat().st_size > 1000
    # no overwrite without --overwrite, and nothing is touched
    before = (tmp_path / "fit" / "result.json").stat().st_mtime_ns
    res = runner.invoke(cli, ["fit", str(tmp_path / "obs"), "--out", str(tmp_path / "fit")])
    assert res.exit_code == 2 and "already holds fit results" in res.output
    assert (tmp_path / "fit" / "result.json").stat().st_mtime_ns == before


def test_fit_example(tmp_path):
    res = CliRunner().invoke(cli, ["fit", "--example", "towel-fold", "--out", str(tmp_path / "out")])
    assert res.exit_code == 0, res.output
    assert "mean vertex error" in res.output


def test_list_methods():
    res = CliRunner().invoke(cli, ["fit", "--list-methods"])
    assert res.exit_code == 0 and {line.split()[0] for line in res.output.splitlines()} >= {"template", "rigid-icp"}


@pytest.mark.parametrize("args, message", [
    (["fit", "NOPE"], "NOPE: no such observation folder"),
    (["fit"], "give OBS_DIR, --example NAME, or --rgb/--depth/--intrinsics"),
    (["fit", "--example", "towel-fold", "--method", "magic"], "unknown method 'magic'"),
    (["render", "missing.obj", "--camera", "c.json", "--out", "o"], "missing.obj: no such mesh file"),
])
def test_exception(tmp_path, monkeypatch, args, message):
    monkeypatch.chdir(tmp_path)
    res = CliRunner().invoke(cli, args)
    assert res.exit_code == 2
    assert message in res.output
    assert "Traceback" not in res.output


def test_bad_camera_message(tmp_path, mesh_and_camera):
    mesh, camera = mesh_and_camera
    data = json.loads(camera.read_text())
    del data["cy"]
    camera.write_text(json.dumps(data))
    res = CliRunner().invoke(cli, ["render", str(mesh), "--camera", str(camera), "--out", str(tmp_path / "o")])
    assert res.exit_code == 2 and "camera.json: missing camera field(s) ['cy']" in res.output


def test_bad_depth_png(tmp_path):
    import shutil

    import cv2
    import numpy as np

    obs = shutil.copytree(sft.example_path("towel-fold"), tmp_path / "obs")
    cv2.imwrite(str(obs / "depth.png"), np.zeros((128, 128), np.uint8))
    res = CliRunner().invoke(cli, ["fit", str(obs), "--out", str(tmp_path / "fit")])
    assert res.exit_code == 2 and "depth.png: expected a 16-bit image" in res.output
    assert not (tmp_path / "fit").exists()  # nothing written on failure


def test_debug_raises(tmp_path):
    res = CliRunner().invoke(cli, ["--debug", "fit", str(tmp_path / "nope")])
    assert res.exit_code != 0 and isinstance(res.exception, sft.InputError)


@pytest.mark.slow
def test_subprocess(tmp_path, mesh_and_camera):
    mesh, camera = mesh_and_camera
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    sft_exe = [sys.executable, "-m", "sft_cli.main"]
    subprocess.run(sft_exe + ["render", str(mesh), "--camera", str(camera), "--out", str(tmp_path / "obs")], check=True, env=env)
    done = subprocess.run(sft_exe + ["fit", str(tmp_path / "obs"), "--out", str(tmp_path / "fit")], capture_output=True, text=True, env=env)
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "fit" / "mesh.obj").is_file()
    bad = subprocess.run(sft_exe + ["fit", str(tmp_path / "missing")], capture_output=True, text=True, env=env)
    assert bad.returncode == 2 and "no such observation folder" in bad.stderr and "Traceback" not in bad.stderr


def test_fit_fails_with_a_message_when_the_method_fails(tmp_path, oblique_camera):
    plain = sft.Template.grid(2.0, 3.0, 5, 7, texture="plain", texture_px_per_unit=16)
    mesh = plain.save(tmp_path / "plain.obj")
    camera = oblique_camera.save(tmp_path / "camera.json")
    runner = CliRunner()
    assert runner.invoke(cli, ["render", str(mesh), "--camera", str(camera), "--out", str(tmp_path / "obs")]).exit_code == 0
    res = runner.invoke(cli, ["fit", str(tmp_path / "obs"), "--template", str(mesh), "--method", "convex-sft",
                              "--out", str(tmp_path / "fit")])
    assert res.exit_code != 0 and "too few texture matches" in res.output
    assert json.loads((tmp_path / "fit" / "result.json").read_text())["success"] is False


def test_internal_error_exit_code(tmp_path, monkeypatch):
    """A bug (any exception that is not an InputError) says "internal error", names the exception,
    points to --debug and exits 1; an InputError exits 2."""
    import sft.pipeline.folder as folder

    def bug(*args, **kwargs):
        raise KeyError("oops")

    monkeypatch.setattr(folder, "fit", bug)
    res = CliRunner().invoke(cli, ["fit", "--example", "towel-fold", "--method", "template", "--out", str(tmp_path / "o")])
    assert res.exit_code == 1, res.output
    assert "Internal error in `sft fit`: KeyError: 'oops'" in res.output and "--debug" in res.output
    res = CliRunner().invoke(cli, ["--debug", "fit", "--example", "towel-fold", "--method", "template", "--out", str(tmp_path / "p")])
    assert isinstance(res.exception, KeyError)


def test_set_and_settings_options(tmp_path):
    runner = CliRunner()
    res = runner.invoke(cli, ["fit", "--example", "towel-fold", "--method", "rigid-icp", "--set", "iterations=7",
                              "--out", str(tmp_path / "a")])
    assert res.exit_code == 0, res.output
    record = json.loads((tmp_path / "a" / "result.json").read_text())
    assert record["settings"] == {"max_distance": None, "iterations": 7, "surface_points": 4000}
    # a result.json reproduces its fit
    res = runner.invoke(cli, ["fit", "--example", "towel-fold", "--method", "rigid-icp", "--settings",
                              str(tmp_path / "a" / "result.json"), "--out", str(tmp_path / "b")])
    assert res.exit_code == 0, res.output
    assert json.loads((tmp_path / "b" / "result.json").read_text())["settings"] == record["settings"]
    res = runner.invoke(cli, ["fit", "--method", "hybrid", "--show-settings", "--set", "refine.iterations=9"])
    assert res.exit_code == 0 and json.loads(res.output)["refine"]["iterations"] == 9
    # an unknown key: exit 2, one line, nothing written
    res = runner.invoke(cli, ["fit", "--example", "towel-fold", "--set", "refine.iteratons=5", "--out", str(tmp_path / "c")])
    assert res.exit_code == 2 and "unknown setting 'refine.iteratons'" in res.output and not (tmp_path / "c").exists()
    res = runner.invoke(cli, ["bench", "--data", str(tmp_path), "--methods", "template", "--set", "hybrid:starts=all",
                              "--out", str(tmp_path / "d")])
    assert res.exit_code == 2 and "method 'hybrid' is not in --methods template" in res.output


def test_list_examples_and_every_example_loads():
    from sft.examples import EXAMPLES

    res = CliRunner().invoke(cli, ["fit", "--list-examples"])
    assert res.exit_code == 0 and [line.split()[0] for line in res.output.splitlines()] == list(EXAMPLES)
    assert set(EXAMPLES) >= {"towel", "towel-fold", "towel-plain", "towel-sensor"}
    for name in ("towel", "towel-fold", "towel-plain"):
        obs = sft.Observation.load(sft.example_path(name))
        truth = sft.Template.load(sft.example_path(name) / "gt_mesh.obj")
        assert obs.mask.any() and truth.verts.shape == (651, 3)
    assert (sft.example_path("towel-sensor") / "intrinsics.json").is_file()
    with pytest.raises(sft.InputError, match="unknown example 'nope'; available: towel, towel-fold"):
        sft.example_path("nope")


@pytest.mark.slow
def test_the_first_example_is_typical(tmp_path):
    """The README's first command fits a typical sample: `hybrid` within 0.03 (the `paper` median is
    about 0.013), marked good; the hard fold stays hard for the flat placement."""
    res = CliRunner().invoke(cli, ["fit", "--example", "towel", "--out", str(tmp_path / "typical")])
    assert res.exit_code == 0, res.output
    record = json.loads((tmp_path / "typical" / "result.json").read_text())
    assert record["mean_vertex_error"] < 0.03 and record["quality"]["quality"] == "good"
    assert (tmp_path / "typical" / "view.html").is_file() and (tmp_path / "typical" / "mesh.png").is_file()


@pytest.fixture
def keep_threads():
    n = torch.get_num_threads()
    yield
    torch.set_num_threads(n)


def test_threads_option(tmp_path, keep_threads):
    """--threads sets torch's threads for the fit and result.json records them; 0 is refused."""
    want = 2 if torch.get_num_threads() == 1 else 1
    res = CliRunner().invoke(cli, ["fit", "--example", "towel-fold", "--method", "template", "--threads", str(want),
                                   "--out", str(tmp_path / "a")])
    assert res.exit_code == 0, res.output
    assert torch.get_num_threads() == want
    assert json.loads((tmp_path / "a" / "result.json").read_text())["threads"] == want
    res = CliRunner().invoke(cli, ["fit", "--example", "towel-fold", "--method", "template", "--threads", "0",
                                   "--out", str(tmp_path / "b")])
    assert res.exit_code == 2 and "--threads" in res.output and not (tmp_path / "b").exists()


@pytest.mark.parametrize("args, message", [
    (["--widths", "8,8"], "widths must be four integers"),
    (["--widths", "8,a,8,8"], "four comma-separated integers"),
    (["--model", "deformnet", "--widths", "8,8,8,8"], "--widths applies to --model dense only"),
])
def test_train_dense_widths_errors(tmp_path, args, message):
    """A bad ``--widths`` is refused with exit code 2 before any data is read or anything written."""
    args = ["train", "--data", str(tmp_path / "nope"), "--out", str(tmp_path / "run")] + (
        args if "--model" in args else ["--model", "dense"] + args)
    res = CliRunner().invoke(cli, args)
    assert res.exit_code == 2 and message in res.output, res.output
    assert not (tmp_path / "run").exists()
