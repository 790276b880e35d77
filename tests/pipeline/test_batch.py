"""Batch fits: many folders, one summary, failures recorded, resumable."""

from __future__ import annotations

import csv
import json
import shutil

import pytest
from click.testing import CliRunner

import sft
from sft.pipeline.batch import SUMMARY_FIELDS, fit_batch, fit_inputs, raw_camera_files
from sft_cli.main import cli


@pytest.fixture
def frames(tmp_path):
    """Two copies of the bundled observation, a camera's raw files, and a folder that is neither."""
    root = tmp_path / "frames"
    for name in ("a", "b"):
        shutil.copytree(sft.example_path("towel-fold"), root / name)
    shutil.copytree(sft.example_path("towel-sensor"), root / "raw")
    (root / "notes").mkdir()
    (root / "notes" / "readme.txt").write_text("not a frame")
    return root


def test_fit_inputs(frames):
    assert fit_inputs([frames]) == [frames / n for n in ("a", "b", "notes", "raw")]
    assert fit_inputs([frames / "a", frames / "b"]) == [frames / "a", frames / "b"]
    assert raw_camera_files(frames / "raw") is not None and raw_camera_files(frames / "a") is None
    with pytest.raises(sft.InputError, match="no such observation folder"):
        fit_inputs([frames / "missing"])
    with pytest.raises(sft.InputError, match="no observation folders given"):
        fit_inputs([])


def test_batch_records_failures_and_resumes(frames, tmp_path):
    out = tmp_path / "fits"
    summary = fit_batch([frames], out, method="template", camera_options={"fit_scale": True}, progress=False)
    rows = {r["frame"]: r for r in summary["frames"]}
    assert [r["frame"] for r in summary["frames"]] == ["a", "b", "notes", "raw"]
    assert rows["a"]["status"] == "ok" and rows["a"]["success"] and rows["a"]["mean_vertex_error"] > 0
    assert rows["raw"]["status"] == "ok" and (out / "raw" / "observation").is_dir()  # through the camera path
    assert rows["notes"]["status"] == "input error" and "camera.json" in rows["notes"]["message"]
    assert not (out / "notes").exists()  # nothing half-written for the failed frame
    assert summary["failed"] == 1 and summary["counts"] == {"ok": 3, "input error": 1}
    # the same fit as `sft fit a --out`: one result.json per frame
    single = json.loads((out / "a" / "result.json").read_text())
    assert single["method"] == "template" and single["mean_vertex_error"] == rows["a"]["mean_vertex_error"]
    with open(out / "summary.csv") as fh:
        table = list(csv.DictReader(fh))
    assert tuple(table[0]) == SUMMARY_FIELDS and [r["frame"] for r in table] == ["a", "b", "notes", "raw"]
    assert json.loads((out / "summary.json").read_text())["frames"] == json.loads(json.dumps(summary["frames"]))
    # resumed: only the failed frame is tried again; --overwrite fits all again
    again = fit_batch([frames], out, method="template", camera_options={"fit_scale": True}, progress=False)
    assert again["fitted_this_run"] == 1 and [r["status"] for r in again["frames"]] == ["ok", "ok", "input error", "ok"]
    assert fit_batch([frames], out, method="template", overwrite=True, camera_options={"fit_scale": True},
                     progress=False)["fitted_this_run"] == 4


def test_batch_bad_arguments(frames, tmp_path):
    with pytest.raises(sft.InputError, match="workers must be an integer >= 1"):
        fit_batch([frames], tmp_path / "o", method="template", workers=0)
    with pytest.raises(sft.InputError, match="unknown setting"):
        fit_batch([frames], tmp_path / "o", method="template", settings={"iterations": 3})


def test_cli_batch(frames, tmp_path):
    runner = CliRunner()
    res = runner.invoke(cli, ["fit", str(frames / "a"), str(frames / "b"), "--method", "template", "--out", str(tmp_path / "ok")])
    assert res.exit_code == 0, res.output
    assert "2 frames (2 ok; 2 fitted now)" in res.output and (tmp_path / "ok" / "b" / "mesh.obj").is_file()
    res = runner.invoke(cli, ["fit", str(frames), "--method", "template", "--fit-scale", "--out", str(tmp_path / "all")])
    assert res.exit_code == 1 and "notes: input error" in res.output and "1 input error, 3 ok" in res.output


@pytest.mark.slow
def test_batch_with_two_workers_gives_the_same_fits(frames, tmp_path):
    """(The raw camera frame's table plane comes from Open3D's RANSAC, which varies between runs.)"""
    camera = {"fit_scale": True}
    one = fit_batch([frames], tmp_path / "one", method="rigid-icp", camera_options=camera, progress=False)
    two = fit_batch([frames], tmp_path / "two", method="rigid-icp", workers=2, camera_options=camera, progress=False)
    for a, b in zip(one["frames"], two["frames"]):
        assert (a["frame"], a["status"]) == (b["frame"], b["status"])
        if a["frame"] in ("a", "b"):  # observation folders: the same fit to the bit
            assert a["mean_vertex_error"] == b["mean_vertex_error"]
