"""Settings objects: validation, the JSON round trip, --set overrides and their errors."""

from __future__ import annotations

import json

import pytest

import sft
from sft.pipeline.registry import available_methods, get_method, method_settings
from sft.refine import LossWeights, RefineSettings
from sft.render.splat import SplatSettings


@pytest.mark.parametrize("method", sorted(available_methods()))
def test_round_trip_every_method(method):
    """JSON -> settings -> JSON gives the same JSON, and equal settings, for every method."""
    cls = get_method(method).settings
    default = cls()
    text = json.dumps(default.to_dict())
    back = cls.from_dict(json.loads(text))
    assert back == default and json.dumps(back.to_dict()) == text


def test_round_trip_of_changed_nested_settings():
    s = method_settings("hybrid", overrides=["refine.iterations=300", "refine.splat.sigma=0.7", "search.left_out=[]",
                                             "refine.landmark_sigma=[0.3, 0.03]", "starts=all", "network.checkpoint=w.pt"])
    assert s.refine.iterations == 300 and s.refine.splat == SplatSettings(sigma=0.7) and s.search.left_out == ()
    assert s.refine.landmark_sigma == (0.3, 0.03) and s.starts == "all" and s.network.checkpoint == "w.pt"
    again = type(s).from_dict(json.loads(json.dumps(s.to_dict())))
    assert again == s


def test_weights_as_preset_or_object():
    custom = RefineSettings(weights=LossWeights(rgb=1.0, edge=3.0))
    back = RefineSettings.from_dict(json.loads(json.dumps(custom.to_dict())))
    assert back == custom and back.loss_weights.edge == 3.0
    assert RefineSettings(weights="wide").loss_weights.flow > 0


def test_unknown_key_fails_before_any_work():
    with pytest.raises(sft.InputError, match=r"unknown setting\(s\) refine.iteratons for RefineSettings; valid: refine.weights"):
        method_settings("hybrid", {"refine": {"iteratons": 3}})
    with pytest.raises(sft.InputError, match=r"unknown setting 'refine.iteratons' for HybridSettings; valid: refine.weights"):
        method_settings("hybrid", overrides=["refine.iteratons=3"])
    with pytest.raises(sft.InputError, match=r"unknown setting\(s\) keep for HybridSettings; valid: network, refine"):
        method_settings("hybrid", {"keep": 3})
    with pytest.raises(sft.InputError, match=r"'refine.weights' is a value, not a group of settings"):
        method_settings("hybrid", overrides=["refine.weights.rgb=1"])


def test_bad_values():
    with pytest.raises(sft.InputError, match="refine.iterations must be an integer >= 1, got 0"):
        RefineSettings(iterations=0)
    with pytest.raises(sft.InputError, match="refine.wide_until must lie in"):
        RefineSettings(wide_until=0.0)
    with pytest.raises(sft.InputError, match=r"starts must be one of \['all', 'auto', 'network'\], got 'every'"):
        method_settings("hybrid", overrides=["starts=every"])
    with pytest.raises(sft.InputError, match="weights.rgb must be a non-negative number"):
        LossWeights(rgb=-1.0)
    with pytest.raises(sft.InputError, match="expected a setting as KEY=VALUE"):
        method_settings("hybrid", overrides=["refine.iterations"])


def test_values_read_as_json_else_text():
    s = method_settings("hybrid", overrides=["iterations_after_starts=null", "classical_start=true", "refine.weights=paper"])
    assert s.iterations_after_starts is None and s.classical_start is True and s.refine.weights == "paper"


def test_a_part_of_nested_settings_keeps_the_outer_defaults():
    """{"refine": {"iterations": 300}} changes hybrid's refinement cap and keeps hybrid's other
    refinement settings (the 'wide' weights, the flow term), not RefineSettings' own defaults."""
    from sft.pipeline.hybrid import HybridSettings

    s = method_settings("hybrid", {"refine": {"iterations": 300}})
    assert s.refine == HybridSettings().refine.replace(iterations=300)
    assert s.refine.weights == "wide" and s.refine.flow_every == 10 and s.refine.optimizer == "lbfgs"
    assert s == method_settings("hybrid", overrides=["refine.iterations=300"])
