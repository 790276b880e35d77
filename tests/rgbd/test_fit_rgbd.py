"""`sft fit` on a camera's raw files: the bundled towel-sensor example and the bad inputs users send."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

import sft
from sft_cli.main import cli


@pytest.fixture
def raw(tmp_path):
    """A copy of the towel-sensor example's files."""
    src = sft.example_path("towel-sensor")
    dst = tmp_path / "raw"
    shutil.copytree(src, dst)
    return dst


def _args(folder):
    return ["--rgb", str(folder / "rgb.png"), "--depth", str(folder / "depth.png"), "--intrinsics", str(folder / "intrinsics.json")]


def test_fit_raw_files_and_no_overwrite(tmp_path, raw):
    runner = CliRunner()
    out = tmp_path / "fit"
    res = runner.invoke(cli, ["fit", *_args(raw), "--fit-scale", "--method", "template", "--out", str(out)])
    assert res.exit_code == 0, res.output
    record = json.loads((out / "result.json").read_text())
    assert record["metres_per_unit"] == pytest.approx(0.1, rel=0.06)
    # The mesh is in metres: the 4 x 6 template is a 0.4 x 0.6 m towel.
    mesh = sft.Template.load(out / "mesh.obj")
    extent = (mesh.verts.max(0).values - mesh.verts.min(0).values)[:2].sort().values
    np.testing.assert_allclose(extent.numpy(), [0.4, 0.6], rtol=0.08)
    # The flat template at the found pose is the `template` baseline's error on the clean towel, or near it.
    assert record["mean_vertex_error"] < 1.2
    # The prepared observation is kept and fits again as an ordinary observation folder.
    obs = sft.Observation.load(out / "observation")
    assert obs.mask.any() and (obs.width, obs.height) == (128, 128)
    before = (out / "mesh.obj").read_bytes()
    again = runner.invoke(cli, ["fit", *_args(raw), "--fit-scale", "--method", "template", "--out", str(out)])
    assert again.exit_code == 2 and "--overwrite" in again.output
    assert (out / "mesh.obj").read_bytes() == before


def test_folder_of_raw_files_is_recognised(tmp_path, raw):
    res = CliRunner().invoke(cli, ["fit", str(raw), "--fit-scale", "--method", "template", "--out", str(tmp_path / "fit")])
    assert res.exit_code == 0, res.output
    assert "metres_per_unit" in json.loads((tmp_path / "fit" / "result.json").read_text())


def test_bad_raw_inputs(tmp_path, raw):
    runner = CliRunner()
    # Depth in metres stored where millimetres were declared.
    depth = cv2.imread(str(raw / "depth.png"), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(raw / "depth_m.png"), np.round(depth / 1000.0).astype(np.uint16))
    args = _args(raw)
    args[3] = str(raw / "depth_m.png")
    res = runner.invoke(cli, ["fit", *args, "--fit-scale", "--out", str(tmp_path / "a")])
    assert res.exit_code == 2 and "--depth-scale 1" in res.output
    # All-invalid depth.
    cv2.imwrite(str(raw / "zero.png"), np.zeros_like(depth))
    args[3] = str(raw / "zero.png")
    res = runner.invoke(cli, ["fit", *args, "--out", str(tmp_path / "b")])
    assert res.exit_code == 2 and "no valid depth" in res.output
    # A truncated colour PNG.
    data = (raw / "rgb.png").read_bytes()
    (raw / "rgb_cut.png").write_bytes(data[: len(data) // 3])
    args = _args(raw)
    args[1] = str(raw / "rgb_cut.png")
    res = runner.invoke(cli, ["fit", *args, "--out", str(tmp_path / "c")])
    assert res.exit_code == 2 and "cannot decode" in res.output
    # The principal point outside the image.
    k = json.loads((raw / "intrinsics.json").read_text())
    k["intrinsic_matrix"][6] = 5000.0
    (raw / "bad_k.json").write_text(json.dumps(k))
    args = _args(raw)
    args[5] = str(raw / "bad_k.json")
    res = runner.invoke(cli, ["fit", *args, "--out", str(tmp_path / "d")])
    assert res.exit_code == 2 and "principal point" in res.output
    # A metric template where the towel is in fact 10 x smaller than the default grid's units.
    res = runner.invoke(cli, ["fit", *_args(raw), "--out", str(tmp_path / "e")])
    assert res.exit_code == 2 and "--fit-scale" in res.output
    # Half the options.
    res = runner.invoke(cli, ["fit", "--rgb", str(raw / "rgb.png"), "--out", str(tmp_path / "f")])
    assert res.exit_code == 2 and "go together" in res.output
    for name in "abcdef":
        assert not (tmp_path / name / "result.json").exists()  # nothing written on failure


@pytest.mark.slow
def test_towel_sensor_is_recovered(tmp_path):
    """The realistic example: sensor noise, holes, flying pixels, a table and a box, no pose, no
    mask, the scale unknown. ARAP-ICP measured 0.115 template units here (2.9% of the shorter side)."""
    out = tmp_path / "fit"
    res = CliRunner().invoke(cli, ["fit", "--example", "towel-sensor", "--fit-scale", "--method", "arap-icp", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert json.loads((out / "result.json").read_text())["mean_vertex_error"] < 0.2
