from __future__ import annotations

import json

import pytest

import sft
from sft.data import generate_split
from sft.errors import InputError
from sft.eval.bench import run_bench
from sft.pipeline.folder import fit_folder, fit_rgbd
from sft.schemas import SCHEMAS, load_schema, schema_path, validate


@pytest.fixture(scope="module")
def fit_result(tmp_path_factory):
    out = tmp_path_factory.mktemp("schema") / "fit"
    fit_folder(sft.example_path("towel-fold"), out, method="template")
    return json.loads((out / "result.json").read_text())


@pytest.fixture(scope="module")
def bench_results(tmp_path_factory):
    root = tmp_path_factory.mktemp("schema-bench")
    template = sft.Template.grid(1.0, 1.4, 6, 8, texture_px_per_unit=32)
    generate_split(root / "data", split="test", template=template, count=2, image_size=(48, 48), workers=1, seed=1, progress=False)
    run_bench(root / "data" / "test", methods=["template"], out=root / "bench", limit=2, progress=False, hausdorff=False,
              figure_samples=1)
    return json.loads((root / "bench" / "results.json").read_text()), json.loads((root / "bench" / "run.json").read_text())


def test_schemas_are_valid_draft_2020_12():
    import jsonschema

    for name in SCHEMAS:
        schema = load_schema(name)
        assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
        jsonschema.Draft202012Validator.check_schema(schema)
        assert schema_path(name).is_file()


def test_fit_result_validates(fit_result):
    validate(fit_result, "result")
    assert fit_result["schema_version"] == 1 and fit_result["quality"]["quality"] in ("good", "poor")
    assert "mean_vertex_error" in fit_result  # the example holds gt_mesh.obj
    validate({**fit_result, "success": False, "quality": None, "a_method_detail": [1, 2]}, "result")


def test_rgbd_fit_result_validates(tmp_path):
    raw = sft.example_path("towel-sensor")
    fit_rgbd(raw / "rgb.png", raw / "depth.png", raw / "intrinsics.json", tmp_path, method="template", fit_scale=True)
    result = json.loads((tmp_path / "result.json").read_text())
    validate(result, "result")
    assert result["mesh_units"] == "metres" and len(result["world_to_camera_metres"]) == 4


def test_bench_results_validate(bench_results):
    results, run = bench_results
    validate(results, "bench-results")
    assert results["schema_version"] == 1 and run["schema_version"] == 1
    assert results["methods"]["template"]["samples"] == 2


def test_missing_field_is_named(fit_result, bench_results):
    for field in ("method", "quality", "schema_version"):
        doc = {k: v for k, v in fit_result.items() if k != field}
        with pytest.raises(InputError, match=rf"result.json: at \$: '{field}' is a required property"):
            validate(doc, "result")
    results = json.loads(json.dumps(bench_results[0]))
    del results["methods"]["template"]["seconds_per_sample"]
    with pytest.raises(InputError, match=r"results.json: at \$.methods.template: 'seconds_per_sample' is a required property"):
        validate(results, "bench-results")


def test_wrong_value_is_named(fit_result):
    doc = json.loads(json.dumps(fit_result))
    doc["quality"]["quality"] = "fine"
    with pytest.raises(InputError, match=r"at \$.quality.quality: 'fine' is not one of \['good', 'poor'\]"):
        validate(doc, "result")
    with pytest.raises(InputError, match=r"at \$.schema_version: 1 was expected"):
        validate({**fit_result, "schema_version": 2}, "result")


def test_exception():
    with pytest.raises(InputError, match="unknown schema 'nope'; available: result, bench-results"):
        schema_path("nope")
