from __future__ import annotations

import numpy as np
import pytest

import sft
from sft.data.quality import sample_quality, summarize_quality
from sft.examples._make import rolled_towel


def test_known_good_and_bad_states():
    t = sft.Template.grid(4.0, 6.0, 11, 16, texture="plain", texture_px_per_unit=8)
    flat = sample_quality(t.verts.numpy(), t, fold_height=0.09)
    assert flat["max_stretch"] == pytest.approx(0.0, abs=1e-6) and flat["self_intersections"] == 0
    assert not flat["folds"] and flat["mean_displacement"] == 0.0

    stretched = t.verts.clone()
    stretched[:, 0] *= 1.1  # 10 % along x
    stretched[:, 2] -= 0.05  # and sunk into the table
    bad = sample_quality(stretched.numpy(), t, fold_height=0.09)
    assert bad["max_stretch"] == pytest.approx(0.1, rel=1e-4)
    assert bad["min_z"] == pytest.approx(-0.05)

    rolled = rolled_towel(t, radius=0.3)  # rolled tighter than its own length: passes through itself
    crossing = sample_quality(rolled.numpy(), t, fold_height=0.09)
    assert crossing["self_intersections"] > 0 and crossing["folds"] and crossing["flipped_fraction"] > 0

    summary = summarize_quality([flat, bad, crossing], radius=0.03, seconds=np.array([1.0, 2.0, 3.0]))
    assert summary["samples"] == 3 and summary["samples_below_table"] == 1
    assert summary["fraction_self_intersecting"] == pytest.approx(1 / 3)
    assert summary["max_edge_stretch"] == pytest.approx(0.1, rel=1e-4)
    assert summary["seconds_per_sample"] == 2.0
