from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner

import sft
from sft.errors import InputError
from sft.geometry.surface import visible_vertices
from sft.pipeline import view as view_module
from sft.pipeline.folder import write_results
from sft.pipeline.view import view_figure, view_fit, write_view
from sft.render.raycast import raycast
from sft.result import FitResult
from sft_cli.main import cli

MAX_PAGE_BYTES = 5_000_000


@pytest.fixture(scope="module")
def towel():
    """The bundled example, the default template, its truth and an estimate a little off it."""
    obs = sft.Observation.load(sft.example_path("towel-fold"))
    template = sft.Template.grid()
    truth = sft.Template.load(sft.example_path("towel-fold") / "gt_mesh.obj").verts
    gen = torch.Generator().manual_seed(0)
    vertices = truth + 0.01 * torch.randn(truth.shape, generator=gen) + torch.tensor([0.0, 0.0, 0.02])
    return obs, template, truth, vertices


def _traces(fig) -> dict:
    return {t.name: t for t in fig.data}


def _png_size(path) -> tuple[int, int]:
    from PIL import Image

    with Image.open(path) as im:
        im.verify()
    with Image.open(path) as im:
        assert im.format == "PNG"
        return im.size


def test_smoke(tmp_path, towel):
    obs, template, truth, vertices = towel
    paths = write_view(tmp_path / "out", obs, template, vertices, truth=truth, title="towel")
    assert set(paths) == {"view.html", "mesh.png"}
    assert all(p.is_file() and p.parent == tmp_path / "out" for p in paths.values())
    html = paths["view.html"].read_text()
    assert paths["view.html"].stat().st_size < MAX_PAGE_BYTES
    assert "plotly" in html.lower()
    for name in ("fitted mesh", "observed points", "visible vertices", "occluded vertices", "vertex error"):
        assert name in html
    assert '<script src="http' not in html and "<script src='http" not in html  # offline: plotly.js is embedded
    width, height = _png_size(paths["mesh.png"])
    assert width > 2 * height  # three panels side by side
    assert not list((tmp_path / "out").glob(".*.tmp"))  # atomic writes leave no temporary file


def test_visible_split(towel):
    obs, template, truth, vertices = towel
    traces = _traces(view_figure(obs, template, vertices, truth=truth))
    face_ids = raycast(vertices, template.faces, obs.camera).face_ids
    visible = visible_vertices(face_ids, template.faces, template.num_verts)
    assert 0 < int(visible.sum()) < template.num_verts  # the example's fold hides some vertices
    v = vertices.numpy().astype(np.float64)
    for name, keep in (("visible vertices", visible.numpy()), ("occluded vertices", ~visible.numpy())):
        shown = np.stack([np.asarray(getattr(traces[name], c), dtype=np.float64) for c in "xyz"], axis=-1)
        np.testing.assert_allclose(shown, v[keep], atol=0.6e-4)  # rounded to 4 decimals
    assert traces["occluded vertices"].marker.symbol == "circle-open"
    # the mesh is coloured by the per-vertex error, ||v_i - v*_i||
    err = (vertices - truth).norm(dim=-1).numpy()
    np.testing.assert_allclose(np.asarray(traces["fitted mesh"].intensity), err, atol=0.6e-4)
    assert len(traces["observed points"].x) <= view_module.MAX_POINTS
    assert view_figure(obs, template, vertices).data[0].intensity is None  # no truth: a plain colour


def test_no_depth_and_failed_fit(tmp_path, small_template, oblique_camera, observe):
    obs = observe(small_template, small_template.verts, oblique_camera, depth=False)
    names = set(_traces(view_figure(obs, small_template, small_template.verts)))
    assert names == {"fitted mesh", "visible vertices", "occluded vertices"}  # no depth: no points
    failed = FitResult(small_template.verts, "x", success=False, message="too few matches")
    fig = view_figure(obs, small_template, failed, title="x")
    assert not fig.data and "too few matches" in fig.layout.title.text
    paths = write_view(tmp_path, obs, small_template, failed, truth=small_template.verts)
    assert "too few matches" in paths["view.html"].read_text()
    assert _png_size(paths["mesh.png"])[0] > 0
    nan = small_template.verts.clone()
    nan[0, 0] = float("nan")
    assert not view_figure(obs, small_template, nan).data


def test_exception(tmp_path, small_template, oblique_camera, observe):
    obs = observe(small_template, small_template.verts, oblique_camera)
    with pytest.raises(InputError, match=r"vertices must have shape \(35, 3\).*got \(34, 3\)"):
        write_view(tmp_path, obs, small_template, small_template.verts[:-1])
    with pytest.raises(InputError, match=r"truth must have shape \(35, 3\)"):
        write_view(tmp_path, obs, small_template, small_template.verts, truth=torch.zeros(3, 3))
    assert not list(tmp_path.iterdir())


def test_cli_no_fit(tmp_path):
    (tmp_path / "empty").mkdir()
    res = CliRunner().invoke(cli, ["view", str(tmp_path / "empty")])
    assert res.exit_code == 2
    assert "no fit here (expected result.json" in res.output and len(res.output.strip().splitlines()) == 1
    assert not list((tmp_path / "empty").iterdir())
    with pytest.raises(InputError, match="no fit here"):
        view_fit(tmp_path / "missing")
    assert not (tmp_path / "missing").exists()


def test_cli_regenerates(tmp_path, towel, monkeypatch):
    obs, template, _, vertices = towel
    folder = tmp_path / "fit"
    result = FitResult(vertices, "test", message="offset truth")
    write_results(folder, obs, template, result, method="test", record={"observation": str(sft.example_path("towel-fold"))})
    (folder / "view.html").unlink(missing_ok=True)
    (folder / "mesh.png").unlink(missing_ok=True)
    opened = []
    monkeypatch.setattr("webbrowser.open", lambda url: opened.append(url) or True)
    runner = CliRunner()
    res = runner.invoke(cli, ["view", str(folder)])
    assert res.exit_code == 0, res.output
    assert res.output.strip() == str(folder / "view.html") and not opened
    html = (folder / "view.html").read_text()
    assert "visible vertices" in html and "vertex error" in html  # the example's gt_mesh.obj gives the error
    assert (folder / "mesh.png").is_file()
    before = (folder / "view.html").stat().st_mtime_ns
    res = runner.invoke(cli, ["view", str(folder), "--open"])
    assert res.exit_code == 0, res.output
    assert opened == [(folder / "view.html").resolve().as_uri()]
    assert (folder / "view.html").stat().st_mtime_ns == before  # an existing page is kept


def test_view_fit_camera_files(tmp_path, small_template, oblique_camera, observe, monkeypatch):
    """A fit of a camera's files: the observation is in FIT_DIR/observation, mesh.obj in metres."""
    obs = observe(small_template, small_template.verts, oblique_camera)
    folder = tmp_path / "fit"
    obs.save(folder / "observation")
    mpu = 0.25
    result = FitResult(small_template.verts, "test", success=False, message="no depth")
    write_results(folder, obs, small_template, result, method="test", mesh_scale=mpu,
                  record={"mesh_units": "metres", "metres_per_unit": mpu})
    (folder / "view.html").unlink(missing_ok=True)
    seen = {}
    real = view_module.write_view

    def spy(out, obs_, template, vertices, **kw):
        seen.update(obs=obs_, vertices=vertices, **kw)
        return real(out, obs_, template, vertices, **kw)

    monkeypatch.setattr(view_module, "write_view", spy)
    assert view_fit(folder) == folder / "view.html" and (folder / "view.html").is_file()
    assert not seen["vertices"] and seen["vertices"].message == "no depth"  # failed fits are not shown
    assert torch.allclose(seen["vertices"].vertices, small_template.verts, atol=1e-5)  # back in template units
    assert seen["obs"].width == obs.width and seen["truth"] is None
    record = json.loads((folder / "result.json").read_text())
    record["metres_per_unit"] = "big"
    (folder / "result.json").write_text(json.dumps(record))
    (folder / "view.html").unlink()
    with pytest.raises(InputError, match="metres_per_unit must be a positive number"):
        view_fit(folder)
