"""The ``hybrid`` pipeline: its start, the other starts and the final refinement's cap."""

from __future__ import annotations

import pytest

import sft
from sft.data import load_split


def hybrid(obs, template, *assignments):
    """``sft.fit`` with ``method='hybrid'`` and ``--set``-style changes of its settings."""
    settings = sft.get_method("hybrid").settings().override(list(assignments))
    return sft.fit(obs, template, method="hybrid", settings=settings)


def test_hybrid_network_per_template(tiny_split):
    """The tiny grid gets the shipped family network; a template that is not a grid gets none and
    starts from the rigid placement, saying why for each network."""
    split = load_split(tiny_split)
    obs = split.observation(0)
    family = hybrid(obs, split.template, "refine.iterations=10")
    assert family and "the family DeformNet" in family.message
    t = split.template
    mesh = sft.Template(t.verts, t.faces, t.uvs, t.texture, grid_shape=None, name="mesh")
    result = hybrid(obs, mesh, "refine.iterations=10")
    assert result and "DeformNet unavailable" in result.message and "another template" in result.message
    assert "not a regular grid" in result.message


def test_hybrid_start_options(tiny_split):
    split = load_split(tiny_split)
    obs = split.observation(0)
    every = hybrid(obs, split.template, "refine.iterations=5", "starts=all")
    assert every and every.info["starts_tried"] >= 4  # the fallback start, 3 relabelings, flat bases
    # The family network's start is among the starts, and it is always refined.
    assert every.info["start"] in every.info["short_scores"] and "family-network" in every.info["short_scores"]
    only = hybrid(obs, split.template, "refine.iterations=5", "starts=network")
    assert only and only.info["start"] == "family-network" and "starts_tried" not in only.info
    bare = hybrid(obs, split.template, "refine.iterations=5", "landmarks=false")
    assert bare and "matches" not in bare.info
    with pytest.raises(sft.InputError, match="starts must be one of"):
        hybrid(obs, split.template, "starts=every")
    # a longer final refinement where the other starts were tried, only there: 1.5 x the cap by default
    default = hybrid(obs, split.template, "refine.iterations=6", "starts=all", "refine.patience=100")
    assert default.info["iterations"] == 9
    longer = hybrid(obs, split.template, "refine.iterations=5", "starts=all", "iterations_after_starts=8",
                    "refine.patience=100")
    assert longer.info["iterations"] == 8
    same = hybrid(obs, split.template, "refine.iterations=5", "starts=network", "iterations_after_starts=8",
                  "refine.patience=100")
    assert same.info["iterations"] == 5
    for bad in (0, 2.5):
        with pytest.raises(sft.InputError, match="iterations_after_starts must be an integer >= 1 or null"):
            hybrid(obs, split.template, f"iterations_after_starts={bad}")


def test_hybrid_classical_start(tiny_split, monkeypatch):
    """``classical_start`` adds the ``arap-icp`` estimate, made from hybrid's own matches, to the starts."""
    import sft.pipeline.hybrid as pipeline_hybrid

    split = load_split(tiny_split)
    obs = split.observation(0)
    seen = []
    real = pipeline_hybrid.estimate_arap_icp

    def spy(obs, template, settings=None, **kwargs):
        seen.append(kwargs.get("matches"))
        return real(obs, template, settings, **kwargs)

    monkeypatch.setattr(pipeline_hybrid, "estimate_arap_icp", spy)
    # (the dense start, which fits arap-icp to its own correspondences, is off here)
    plain = hybrid(obs, split.template, "refine.iterations=3", "starts=all", "classical_start=false", "dense_start=false")
    assert not seen
    with_arap = hybrid(obs, split.template, "refine.iterations=3", "starts=all", "classical_start=true", "dense_start=false")
    assert len(seen) == 1 and seen[0] is not None and int(seen[0].has_depth.sum()) == with_arap.info["matches"]
    assert with_arap.info["starts_tried"] == plain.info["starts_tried"] + 1
    network_only = hybrid(obs, split.template, "refine.iterations=3", "starts=network", "classical_start=true",
                          "dense_start=false")
    assert len(seen) == 1 and "starts_tried" not in network_only.info  # only where the other starts are tried


def test_hybrid_weak_start_competes_with_arap_icp(tiny_split):
    """No network is made for the tiny template (the family one serves it): with
    ``classical_start='auto'`` (the default) its start and the ``arap-icp`` estimate compete even
    where no other starts are tried, and the search keeps the better by its short refinement's score."""
    split = load_split(tiny_split)
    obs = split.observation(0).without_rgb()  # no texture matches: no fold starts either
    auto = hybrid(obs, split.template, "refine.iterations=3", "starts=auto", "dense_start=false")
    assert auto.info["starts_tried"] == 2 and len(auto.info["short_scores"]) == 2
    assert "arap-icp" in auto.info["short_scores"]
    best = min(auto.info["short_scores"], key=auto.info["short_scores"].get)
    assert auto.info["start"] == best
    if best == "arap-icp":  # the message says why the search ran, and not that there is no network
        assert "the family network is made for no one template" in auto.message
        assert "no network made" not in auto.message
    else:  # the network's own start won: no note on another start
        assert "(start " not in auto.message
    off = hybrid(obs, split.template, "refine.iterations=3", "starts=auto", "classical_start=false", "dense_start=false")
    assert "starts_tried" not in off.info or "arap-icp" not in off.info.get("short_scores", {})
    # the shipped (family) dense model cannot tell this asymmetric texture's labelling, and there
    # are no texture matches to choose one: where the search runs its start competes in all four
    auto = hybrid(obs, split.template, "refine.iterations=3", "starts=auto")
    assert auto.info["starts_tried"] == 6 and auto.info["dense_matches"] > 0
    assert {f"dense-{k}" for k in range(4)} <= set(auto.info["short_scores"])
    # and where it does not run (the network's start alone), none is tried unless asked for
    alone = hybrid(obs, split.template, "refine.iterations=3", "starts=network", "classical_start=false")
    assert "starts_tried" not in alone.info and "dense_matches" not in alone.info
    dense = hybrid(obs, split.template, "refine.iterations=3", "starts=network", "classical_start=false", "dense_start=true")
    assert dense.info["starts_tried"] == 5 and dense.info["dense_matches"] > 0
    # on a plain cloth every labelling is right: the default tries the one dense start
    plain = split.template.with_texture("plain")
    one = hybrid(split.observation(0).without_rgb(), plain, "refine.iterations=3", "starts=auto")
    assert one.info["starts_tried"] == 3 and "dense" in one.info["short_scores"]
