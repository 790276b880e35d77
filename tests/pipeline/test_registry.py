from __future__ import annotations

import pytest
import torch

import sft
from sft.classical.settings import RigidIcpSettings, TemplateSettings
from sft.pipeline.hybrid import HybridSettings
from sft.result import FitResult


def test_registry_and_fit(small_template):
    assert "template" in sft.available_methods()
    obs = sft.Observation.load(sft.example_path("towel-fold"))
    result = sft.fit(obs, small_template, method="template")
    # a rigid placement on the table: rest edge lengths kept, every vertex at z = 0
    from sft.geometry import edge_lengths

    lengths = edge_lengths(result.vertices[None], small_template.edges)[0]
    assert result and torch.allclose(lengths, small_template.rest_edge_lengths, atol=1e-5)
    assert torch.allclose(result.vertices[:, 2], torch.zeros(small_template.num_verts), atol=1e-6)
    assert result.info["seconds"] >= 0


def test_failed_result_is_falsy():
    failed = FitResult(vertices=torch.zeros(3, 3), method="x", success=False, message="too few matches")
    assert not failed and failed.message == "too few matches"


def test_exception(small_template):
    obs = sft.Observation.load(sft.example_path("towel-fold"))
    with pytest.raises(ValueError, match="unknown method 'nope'; available: .*template"):
        sft.fit(obs, small_template, method="nope")
    with pytest.raises(TypeError, match="observation must be an sft.Observation"):
        sft.fit("obs", small_template)
    with pytest.raises(ValueError, match="already registered"):
        sft.register_method("template", settings=TemplateSettings)(lambda obs, template, settings: None)
    with pytest.raises(ValueError, match="settings must be a Settings subclass"):
        sft.register_method("_test_no_settings", settings=dict)
    with pytest.raises(sft.InputError, match="settings for 'template' must be a TemplateSettings or a mapping, got HybridSettings"):
        sft.fit(obs, small_template, method="template", settings=HybridSettings())


def test_fit_records_its_settings(small_template):
    obs = sft.Observation.load(sft.example_path("towel-fold"))
    result = sft.fit(obs, small_template, method="rigid-icp", settings={"iterations": 5})
    assert result.settings == RigidIcpSettings(iterations=5).to_dict()
    assert RigidIcpSettings.from_dict(result.settings) == RigidIcpSettings(iterations=5)


def test_bad_method_output(small_template):
    @sft.register_method("_test_broken", settings=TemplateSettings)
    def broken(obs, template, settings):
        return FitResult(vertices=torch.zeros(2, 3), method="_test_broken")

    obs = sft.Observation.load(sft.example_path("towel-fold"))
    with pytest.raises(RuntimeError, match=r"returned vertices of shape \(2, 3\), expected \(35, 3\)"):
        sft.fit(obs, small_template, method="_test_broken")
