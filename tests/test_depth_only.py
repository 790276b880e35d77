"""Depth-only input (issue 18, item 4): an observation folder without rgb.png, and `sft fit --depth
--intrinsics` without `--rgb`. Every method runs without colour terms and says so; convex-sft,
which stands on texture matches, is refused before anything is written."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch
from click.testing import CliRunner

import sft
from sft.errors import InputError
from sft.schemas import validate
from sft_cli.main import cli


@pytest.fixture
def depth_only_towel(tmp_path):
    """A copy of the bundled `towel` example without its rgb.png (gt_mesh.obj kept)."""
    folder = shutil.copytree(sft.example_path("towel"), tmp_path / "towel")
    (folder / "rgb.png").unlink()
    return folder


def _depth_only(observe, template, camera):
    v = template.verts.clone()
    v[:, 2] = 0.2 * torch.cos(1.5 * v[:, 1])
    return observe(template, v, camera).without_rgb(), v


def test_round_trip(tmp_path, small_template, oblique_camera, observe):
    obs, _ = _depth_only(observe, small_template, oblique_camera)
    assert obs.has_rgb is False and obs.rgb.shape == (3, 60, 80) and not obs.rgb.any()
    # Saving over a folder that held colour removes its stale rgb.png.
    observe(small_template, small_template.verts, oblique_camera).save(tmp_path / "obs")
    assert (tmp_path / "obs" / "rgb.png").is_file()
    obs.save(tmp_path / "obs")
    assert not (tmp_path / "obs" / "rgb.png").exists()
    back = sft.Observation.load(tmp_path / "obs")
    assert back.has_rgb is False and not back.rgb.any()
    assert torch.allclose(back.depth, obs.depth, atol=1e-3) and torch.equal(back.mask, obs.mask)
    assert back.to("cpu").has_rgb is False
    # An observation with colour keeps it.
    assert sft.Observation.load(sft.example_path("towel")).has_rgb is True


def test_from_images_without_rgb(oblique_camera):
    depth = torch.zeros(1, 60, 80)
    depth[:, 20:40, 30:50] = 5.0
    obs = sft.Observation.from_images(None, depth, oblique_camera)
    assert obs.has_rgb is False and obs.rgb.shape == (3, 60, 80) and obs.rgb.dtype == torch.float32
    assert torch.equal(obs.mask, depth > 0)


def test_exception(tmp_path, oblique_camera):
    depth = torch.full((1, 60, 80), 5.0)
    rgb = torch.full((3, 60, 80), 0.5)
    with pytest.raises(TypeError, match="has_rgb must be a bool, got str"):
        sft.Observation(rgb=torch.zeros(3, 60, 80), depth=depth, normals=torch.zeros(3, 60, 80), mask=depth > 0,
                        camera=oblique_camera, has_rgb="no")
    with pytest.raises(InputError, match=r"has_rgb is False but rgb holds colour.*without_rgb"):
        sft.Observation(rgb=rgb, depth=depth, normals=torch.zeros(3, 60, 80), mask=depth > 0, camera=oblique_camera,
                        has_rgb=False)


def test_load_refuses_depth_only_without_depth(tmp_path, depth_only_towel):
    import cv2

    cv2.imwrite(str(depth_only_towel / "depth.png"), np.zeros((128, 128), np.uint16))
    with pytest.raises(InputError, match=r"depth.png: depth-only observation \(no rgb.png\) but the depth has no valid pixel"):
        sft.Observation.load(depth_only_towel)
    res = CliRunner().invoke(cli, ["fit", str(depth_only_towel), "--method", "template", "--out", str(tmp_path / "fit")])
    assert res.exit_code == 2 and "depth-only observation (no rgb.png) but the depth has no valid pixel" in res.output
    assert not (tmp_path / "fit").exists()  # nothing written


def test_load_refuses_depth_only_without_depth_in_the_mask(tmp_path, depth_only_towel):
    import cv2

    mask = cv2.imread(str(depth_only_towel / "mask.png"), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(depth_only_towel / "mask.png"), np.where(mask > 127, 0, 255).astype(np.uint8))  # the background
    with pytest.raises(InputError, match="no pixel inside mask.png has valid depth"):
        sft.Observation.load(depth_only_towel)


def test_no_texture_matches_without_colour():
    from sft.classical.matching import texture_matches

    obs = sft.Observation.load(sft.example_path("towel"))
    template = sft.Template.grid()
    assert len(texture_matches(obs, template)) > 10  # the colour image has matches
    empty = texture_matches(obs.without_rgb(), template)
    assert len(empty) == 0 and empty.counts["colour"] == 0


def test_refine_without_colour_terms(small_template, oblique_camera, observe):
    """The colour terms read 0 (never computed) and the landmarks are left out, even when given;
    the other terms still pull the start onto the observed depth."""
    from sft.classical.matching import texture_matches
    from sft.refine.refine import RefineSettings, refine

    obs, truth = _depth_only(observe, small_template, oblique_camera)
    matches = texture_matches(observe(small_template, truth, oblique_camera), small_template)
    start = small_template.verts.clone()
    settings = RefineSettings(iterations=30, weights="wide", flow_every=10, wide_until=0.6)
    result = refine(obs, small_template, start, settings, matches=matches)
    assert result.used_colour is False and result.used_depth is True
    for step in result.history:
        assert step["rgb"] == step["rgb_coarse"] == step["flow"] == step["landmarks"] == 0.0
    assert result.history[-1]["depth"] < result.history[0]["depth"]
    with_colour = refine(observe(small_template, truth, oblique_camera), small_template, start, settings, matches=matches)
    assert with_colour.used_colour is True and with_colour.history[0]["rgb"] > 0.0


def test_refine_without_colour_keeps_matches_made_without_colour(small_template, oblique_camera, observe):
    """Correspondences made without colour (a dense network's: ``from_colour`` False) stay the
    landmarks of a depth-only refinement, and pull the start towards the truth."""
    import dataclasses

    from sft.classical.matching import texture_matches
    from sft.refine.refine import RefineSettings, refine

    obs, truth = _depth_only(observe, small_template, oblique_camera)
    colour = texture_matches(observe(small_template, truth, oblique_camera), small_template)
    depth_made = dataclasses.replace(colour, from_colour=False)
    assert depth_made.subset(np.arange(3)).from_colour is False
    start = small_template.verts.clone()
    settings = RefineSettings(iterations=10, weights="wide", flow_every=10, wide_until=0.6)
    kept = refine(obs, small_template, start, settings, matches=depth_made)
    assert kept.history[0]["landmarks"] > 0.0 and kept.history[0]["rgb"] == 0.0
    dropped = refine(obs, small_template, start, settings, matches=colour)
    assert dropped.history[0]["landmarks"] == 0.0
    def err(v):
        return float((v - truth).norm(dim=-1).mean())

    assert err(kept.vertices) < err(dropped.vertices) < err(start)


def test_convex_sft_needs_colour():
    from sft.classical.convex import estimate_convex_sft

    obs = sft.Observation.load(sft.example_path("towel")).without_rgb()
    with pytest.raises(InputError, match="convex-sft needs colour"):
        estimate_convex_sft(obs, sft.Template.grid())
    with pytest.raises(InputError, match=r"method 'convex-sft' needs colour .* methods that run on depth alone: .*arap-icp"):
        sft.fit(obs, method="convex-sft")


def test_deformnet_without_colour():
    """The shipped network, given depth and normals and a grey cloth, and its placement's half turn
    chosen by depth: on `towel` 0.036 (0.023 with colour; 4.0 with a black image and the half turn
    chosen by a black image's colours)."""
    obs = sft.Observation.load(sft.example_path("towel")).without_rgb()
    truth = sft.Template.load(sft.example_path("towel") / "gt_mesh.obj").verts
    result = sft.fit(obs, method="deformnet")
    assert result and "depth only" in result.message
    assert float((result.vertices - truth).norm(dim=-1).mean()) < 0.08


def test_fit_depth_only_folder(tmp_path, depth_only_towel):
    res = CliRunner().invoke(cli, ["fit", str(depth_only_towel), "--method", "arap-icp", "--out", str(tmp_path / "fit")])
    assert res.exit_code == 0, res.output
    assert "depth only: colour terms off" in res.output and "up to the cloth's symmetries" in res.output
    record = json.loads((tmp_path / "fit" / "result.json").read_text())
    validate(record, "result")
    assert record["inputs_used"] == {"rgb": False, "depth": True, "normals": "normals.png", "mask": "mask.png"}
    assert record["colour_terms"].startswith("off: depth-only input")
    assert "no landmarks" in record["message"] and record["info"]["matches"] == 0
    assert record["mean_vertex_error_symmetric"] < 0.2  # measured 0.098 (0.030 with colour)
    assert (tmp_path / "fit" / "comparison.png").stat().st_size > 1000 and (tmp_path / "fit" / "mesh.png").is_file()


def test_fit_with_colour_records_it(tmp_path):
    res = CliRunner().invoke(cli, ["fit", "--example", "towel", "--method", "template", "--out", str(tmp_path / "fit")])
    assert res.exit_code == 0, res.output
    record = json.loads((tmp_path / "fit" / "result.json").read_text())
    assert record["inputs_used"]["rgb"] is True and "colour_terms" not in record
    assert record["mean_vertex_error_symmetric"] <= record["mean_vertex_error"]


def test_method_needing_colour_writes_nothing(tmp_path, depth_only_towel):
    res = CliRunner().invoke(cli, ["fit", str(depth_only_towel), "--method", "convex-sft", "--out", str(tmp_path / "fit")])
    assert res.exit_code == 2
    assert "method 'convex-sft' needs colour" in res.output and "Traceback" not in res.output
    assert not (tmp_path / "fit").exists()
    # the raw-camera path refuses it before reading or writing anything too
    raw = sft.example_path("towel-sensor")
    res = CliRunner().invoke(cli, ["fit", "--depth", str(raw / "depth.png"), "--intrinsics", str(raw / "intrinsics.json"),
                                   "--fit-scale", "--method", "convex-sft", "--out", str(tmp_path / "raw")])
    assert res.exit_code == 2 and "needs colour" in res.output and not (tmp_path / "raw").exists()


def test_failed_fit_view_without_colour(tmp_path):
    from sft.pipeline.view import write_view

    obs = sft.Observation.load(sft.example_path("towel")).without_rgb()
    template = sft.Template.grid()
    failed = sft.FitResult(template.verts.clone(), "x", success=False, message="no estimate here")
    paths = write_view(tmp_path, obs, template, failed)
    assert paths["mesh.png"].stat().st_size > 1000


def test_raw_files_without_rgb_are_recognised(tmp_path):
    from sft.pipeline.batch import raw_camera_files

    raw = sft.example_path("towel-sensor")
    folder = tmp_path / "raw"
    folder.mkdir()
    for name in ("depth.png", "intrinsics.json"):
        shutil.copy(raw / name, folder / name)
    assert raw_camera_files(folder) == (None, folder / "depth.png", folder / "intrinsics.json")
    assert raw_camera_files(raw)[0] == raw / "rgb.png"


def test_scene_without_colour_needs_something_above_the_table():
    from sft.rgbd.scene import analyse_scene

    camera = sft.Camera(torch.tensor([[60.0, 0, 31.5], [0, 60.0, 31.5], [0, 0, 1]]), None, width=64, height=64)
    table = np.full((64, 64), 1.0, np.float32)  # a fronto-parallel table, nothing on it
    with pytest.raises(InputError, match="no cloth found from depth alone: nothing stands more than 10.0 mm above"):
        analyse_scene(None, table, camera, sft.Template.grid())


def test_fit_depth_and_intrinsics_without_rgb(tmp_path):
    """The towel-sensor frame without its colour image: segmented from depth alone (what stands above
    the table: the box is left out as the smaller object), no registration or focal check."""
    raw = sft.example_path("towel-sensor")
    out = tmp_path / "fit"
    res = CliRunner().invoke(cli, ["fit", "--depth", str(raw / "depth.png"), "--intrinsics", str(raw / "intrinsics.json"),
                                   "--fit-scale", "--method", "template", "--out", str(out)])
    assert res.exit_code == 0, res.output
    record = json.loads((out / "result.json").read_text())
    validate(record, "result")
    assert record["inputs"]["rgb"] is None and record["inputs_used"]["rgb"] is False
    assert record["inputs_used"]["mask"] == "segmented from depth (above the table plane)"
    prep = record["preparation"]
    assert prep["colour"] is False and "skipped" in prep["registration"]
    assert prep["scene"]["segmentation"].startswith("depth only")
    assert sum(c["cloth"] for c in prep["scene"]["clusters"]) == 1
    assert "mean_vertex_error_symmetric" in record  # truth.json lies beside the depth
    assert not (out / "observation" / "rgb.png").exists()
    assert sft.Observation.load(out / "observation").has_rgb is False
