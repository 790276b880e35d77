from __future__ import annotations

import dataclasses
import json

import pytest
import torch

import sft
from sft.errors import InputError
from sft.pipeline.folder import write_results
from sft.pipeline.quality import QualitySettings, fit_quality
from sft.render.raycast import render_template
from sft.result import FitResult


@pytest.fixture(scope="module")
def towel():
    """The bundled folded towel: (observation, grid template, true vertices)."""
    folder = sft.example_path("towel-fold")
    return sft.Observation.load(folder), sft.Template.grid(), sft.Template.load(folder / "gt_mesh.obj").verts


@pytest.fixture(scope="module")
def flat_fit(towel):
    obs, template, _ = towel
    return sft.fit(obs, template, method="template").vertices


def _by_hand(obs, template, verts):
    """IoU and depth residuals from the exact renderer's own images, pixel by pixel."""
    r = render_template(template, obs.camera, verts)
    inter = union = 0
    residuals = []
    for y in range(obs.height):
        for x in range(obs.width):
            seen, drawn = bool(obs.mask[0, y, x]), bool(r.mask[0, 0, y, x])
            inter += seen and drawn
            union += seen or drawn
            d_obs, d_est = float(obs.depth[0, y, x]), float(r.depth[0, 0, y, x])
            if seen and drawn and d_obs > 0 and d_est > 0:
                residuals.append(abs(d_est - d_obs))
    residuals = torch.tensor(residuals, dtype=torch.float64)
    return inter / union, float(residuals.median()), float(residuals.mean())


@pytest.mark.parametrize("which", ["truth", "flat"])
def test_against_render(towel, flat_fit, which):
    obs, template, truth = towel
    verts = truth if which == "truth" else flat_fit
    q = fit_quality(obs, template, verts)
    iou, median, mean = _by_hand(obs, template, verts)
    assert q["silhouette_iou"] == pytest.approx(iou, abs=1e-12)
    assert q["depth_residual_median"] == pytest.approx(median, abs=1e-6)
    assert q["depth_residual_mean"] == pytest.approx(mean, rel=1e-5)
    json.dumps(q)  # JSON-ready


def test_truth_is_good(towel):
    obs, template, truth = towel
    q = fit_quality(obs, template, truth)
    assert q["quality"] == "good" and q["reasons"] == []
    assert q["silhouette_iou"] > 0.95 and q["stretch_max"] < 0.05
    assert q["thresholds"] == QualitySettings().to_dict()


def test_flat_template_is_poor(towel, flat_fit):
    obs, template, _ = towel
    q = fit_quality(obs, template, flat_fit)
    assert q["quality"] == "poor"
    assert q["reasons"] and any("silhouette" in r or "depth" in r for r in q["reasons"])
    assert q["silhouette_iou"] < QualitySettings().min_silhouette_iou


def test_each_threshold_names_itself(towel, flat_fit):
    obs, template, truth = towel
    strict = QualitySettings(min_silhouette_iou=1.0, max_depth_residual=1e-9, max_stretch=1e-9)
    reasons = fit_quality(obs, template, flat_fit, strict)["reasons"]
    assert [r.split()[0] for r in reasons] == ["silhouette", "median", "edge"], reasons
    assert fit_quality(obs, template, truth, strict)["reasons"][0].startswith("median")  # its IoU is 1


def test_stretch_of_a_scaled_mesh(towel):
    obs, template, _ = towel
    q = fit_quality(obs, template, template.verts * 1.1)
    assert q["stretch_mean"] == pytest.approx(0.1, abs=1e-5)
    assert q["stretch_max"] == pytest.approx(0.1, abs=1e-5)


def test_without_depth(towel):
    obs, template, truth = towel
    no_depth = dataclasses.replace(obs, depth=torch.zeros_like(obs.depth))
    q = fit_quality(no_depth, template, truth)
    assert q["depth_residual_median"] is None and q["depth_residual_mean"] is None
    assert "no depth" in q["note"] and q["quality"] == "good"


def test_write_results_records_quality(towel, flat_fit, tmp_path):
    obs, template, truth = towel
    line = write_results(tmp_path / "poor", obs, template, FitResult(flat_fit, "template", message="flat"), method="template")
    assert "quality POOR (silhouette IoU 0.748 < 0.85)" in line
    saved = json.loads((tmp_path / "poor" / "result.json").read_text())
    assert saved["quality"]["quality"] == "poor" and saved["schema_version"] == 1
    assert ", quality good" in write_results(tmp_path / "good", obs, template, FitResult(truth, "x"), method="x")
    failed = FitResult(template.verts, "x", success=False, message="too few matches")
    line = write_results(tmp_path / "failed", obs, template, failed, method="x")
    assert "quality" not in line
    assert json.loads((tmp_path / "failed" / "result.json").read_text())["quality"] is None


def test_exception(towel):
    obs, template, truth = towel
    with pytest.raises(InputError, match=r"min_silhouette_iou must lie in \(0.0, 1.0\], got 0"):
        QualitySettings(min_silhouette_iou=0)
    with pytest.raises(InputError, match="min_silhouette_iou must lie in .* got 1.5"):
        QualitySettings(min_silhouette_iou=1.5)
    with pytest.raises(InputError, match="max_depth_residual must be a positive number, got 'x'"):
        QualitySettings(max_depth_residual="x")
    with pytest.raises(InputError, match="max_stretch must be a positive number, got -1"):
        QualitySettings(max_stretch=-1)
    with pytest.raises(InputError, match="unknown setting.*min_iou"):
        QualitySettings.from_dict({"min_iou": 0.5})
    with pytest.raises(InputError, match=r"vertices must have the template's shape \(651, 3\), got \(3, 3\)"):
        fit_quality(obs, template, truth[:3])
