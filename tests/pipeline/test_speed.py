"""Speed presets: what each resolves to, where they apply, and the errors."""

from __future__ import annotations

import pytest

import sft
from sft.pipeline.registry import SPEEDS, get_method, method_settings


def test_hybrid_presets_resolve_to_the_documented_settings():
    fast, default, accurate = (method_settings("hybrid", speed=s) for s in SPEEDS)
    assert default == sft.get_method("hybrid").settings()
    assert (default.refine.optimizer, default.refine.precondition, default.refine.iterations, default.refine.flow_every,
            default.refine.max_points, default.matching.upscale, default.search.iterations) == ("lbfgs", 0.5, 26, 10, 700, 2, 25)
    assert (fast.refine.optimizer, fast.refine.precondition, fast.refine.iterations, fast.refine.flow_every,
            fast.refine.splat.subdivision, fast.refine.max_points, fast.matching.upscale,
            fast.search.iterations) == ("lbfgs", 0.5, 10, 5, 2, 400, 2, 10)
    assert (accurate.refine.optimizer, accurate.refine.precondition, accurate.refine.iterations,
            accurate.refine.flow_every, accurate.refine.max_points, accurate.matching.upscale,
            accurate.search.iterations) == ("adam", 0.0, 200, 40, 1500, 3, 60)
    # everything else is the default's
    assert accurate.replace(refine=default.refine, search=default.search, matching=default.matching) == default
    assert accurate.matching == default.matching.replace(upscale=3)
    assert fast.refine.replace(iterations=26, flow_every=10, splat=default.refine.splat, max_points=700) == default.refine
    assert fast.refine.splat == default.refine.splat.replace(subdivision=2)
    # --set applies on top of the preset
    assert method_settings("hybrid", None, ["refine.iterations=30"], speed="fast").refine.iterations == 30


def test_speed_errors():
    assert set(get_method("arap-icp").speeds) == {"default"}
    with pytest.raises(sft.InputError, match="method 'arap-icp' has the speed presets default; got 'fast'"):
        method_settings("arap-icp", speed="fast")
    with pytest.raises(sft.InputError, match="give either settings or a speed preset"):
        method_settings("hybrid", {"landmarks": True}, speed="fast")
    with pytest.raises(ValueError, match="presets must be among"):
        sft.pipeline.registry.Method("x", lambda *a: None, type(method_settings("template")), speeds={"turbo": {}})
    with pytest.raises(sft.InputError, match="unknown setting|no setting|refine.fancy"):
        sft.register_method("speed-probe", settings=type(method_settings("hybrid")),
                            speeds={"fast": {"refine.fancy": 1}})(lambda *a: None)


def test_fit_takes_a_speed():
    obs = sft.Observation.load(sft.example_path("towel"))
    result = sft.fit(obs, method="template", speed="default")
    assert result.settings == method_settings("template").to_dict()
    with pytest.raises(sft.InputError, match="has the speed presets default"):
        sft.fit(obs, method="template", speed="accurate")


def test_cli_speed_and_show_settings():
    import json

    from click.testing import CliRunner

    from sft_cli.main import cli

    res = CliRunner().invoke(cli, ["fit", "--method", "hybrid", "--speed", "fast", "--show-settings"])
    assert res.exit_code == 0, res.output
    shown = json.loads(res.output)
    assert shown["refine"]["iterations"] == 10 and shown["refine"]["optimizer"] == "lbfgs"
    assert shown["refine"]["splat"]["subdivision"] == 2
    res = CliRunner().invoke(cli, ["fit", "--method", "hybrid", "--speed", "turbo", "--show-settings"])
    assert res.exit_code != 0 and "turbo" in res.output


# The default before its speed changes (30 iterations, 1,500 observed points, matches on the image
# enlarged three times): the reference the faster default is held to.
_BEFORE = ["refine.iterations=30", "refine.max_points=1500", "matching.upscale=3"]


@pytest.mark.slow
def test_default_keeps_the_accuracy_on_paper_samples(tmp_path):
    """On the first 5 `paper` test samples the default's mean vertex error is within 10% of the
    default's before its speed changes, fitted in the same run."""
    import torch

    from sft.data import load_split
    from sft.eval.protocols import get_protocol, protocol_data

    split = load_split(protocol_data(get_protocol("paper"), tmp_path, limit=5, workers=1, progress=False),
                       allow_incomplete=True)
    before = method_settings("hybrid", overrides=_BEFORE)
    errors = {"default": [], "before": []}
    for i in range(5):
        obs, truth, template = split.observation(i), split.verts(i), split.template_at(i)
        for name, settings in (("default", None), ("before", before)):
            result = sft.fit(obs, template, method="hybrid", settings=settings)
            assert result, result.message
            errors[name].append(float((result.vertices - truth).norm(dim=-1).mean()))
    mean = {k: torch.tensor(v).mean().item() for k, v in errors.items()}
    assert mean["default"] <= 1.10 * mean["before"], errors
