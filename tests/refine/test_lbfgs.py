"""The L-BFGS refinement: the same objective as Adam's, reached in fewer renders."""

from __future__ import annotations

import pytest
import torch

import sft
from sft.refine import RefineSettings, refine


def _error(v, truth) -> float:
    return float((v - truth).norm(dim=-1).mean())


def test_lbfgs_reaches_adams_fit_in_fewer_renders(setup):
    """From a flat sheet at the right height, 60 L-BFGS iterations end at a lower loss than 150 Adam
    steps with at most 60% of Adam's renders, and both recover the bend."""
    t, truth, obs = setup
    start = t.verts + torch.tensor([0.0, 0.0, 0.25])
    adam = refine(obs, t, start, RefineSettings(iterations=150, patience=10**6))
    lbfgs = refine(obs, t, start, RefineSettings(optimizer="lbfgs", iterations=60, patience=10**6))
    assert adam.evaluations == 150 and lbfgs.evaluations <= 2 * 60
    assert lbfgs.evaluations < 0.6 * adam.evaluations
    assert lbfgs.history[-1]["total"] < adam.history[-1]["total"]
    for fit in (adam, lbfgs):
        assert _error(fit.vertices, truth) < 0.3 * _error(start, truth)


def test_lbfgs_history_cap_and_start(setup):
    """Phases of 5 under a cap of 7: iterations 0-4 and 5-6, one history entry at each phase's start
    and one at the end; the first entry is the objective at the start, as Adam's first is."""
    t, truth, obs = setup
    start = truth + torch.tensor([0.05, -0.03, 0.02])
    result = refine(obs, t, start, RefineSettings(optimizer="lbfgs", iterations=7, lbfgs_evaluations=3))
    assert result.iterations == 7 and len(result.history) == 3
    assert 7 <= result.evaluations <= 3 * 7
    adam = refine(obs, t, start, RefineSettings(iterations=1))
    assert result.history[0] == pytest.approx(adam.history[0], rel=1e-5, abs=1e-9)
    assert result.history[-1]["total"] < result.history[0]["total"]


def test_lbfgs_plateau_counts_iterations(setup):
    """With an improvement no step can reach, the plateau stop comes after ``patience`` iterations
    (4 phases of 5 for a patience of 16): the start's phase, then 4 without improving."""
    t, truth, obs = setup
    start = truth + torch.tensor([0.05, -0.03, 0.02])
    result = refine(obs, t, start, RefineSettings(optimizer="lbfgs", iterations=100, patience=16, min_improvement=0.9))
    assert result.converged and result.iterations == 5 * 4 + 1 and len(result.history) == 5


def test_lbfgs_start_search_picks_the_right_start(setup):
    from sft.classical.folds import symmetric_relabelings
    from sft.pipeline.starts import StartSearch, best_start

    t, truth, obs = setup
    starts = symmetric_relabelings(truth, t) + [truth + torch.tensor([0.03, -0.02, 0.01])]
    k, initial, short = best_start(obs, t, starts, refine_settings=RefineSettings(optimizer="lbfgs"),
                                   search=StartSearch(keep=4, iterations=5))
    assert k == len(starts) - 1 and len(initial) == 4 and set(short) == {0, 1, 2, 3}


def test_optimizer_settings_are_checked():
    with pytest.raises(sft.InputError, match=r"refine.optimizer must be one of .*'adam'.*'lbfgs'.*got 'sgd'"):
        RefineSettings(optimizer="sgd")
    with pytest.raises(sft.InputError, match="refine.lbfgs_phase must be an integer >= 1, got 0"):
        RefineSettings(lbfgs_phase=0)
    with pytest.raises(sft.InputError, match="refine.lbfgs_evaluations must be an integer >= 1"):
        RefineSettings(lbfgs_evaluations=0.5)
    s = RefineSettings(optimizer="lbfgs", iterations=40)
    assert RefineSettings.from_dict(s.to_dict()) == s


def test_lbfgs_coarse_to_fine_and_depth_only(setup):
    """A fresh L-BFGS at the fine level (the coarse curvature pairs do not hold there), and a
    depth-only fit without the colour terms; both improve on the start."""
    t, truth, obs = setup
    start = t.verts + torch.tensor([0.0, 0.0, 0.25])
    coarse = refine(obs, t, start, RefineSettings(optimizer="lbfgs", iterations=20, coarse_fraction=0.5))
    assert coarse.iterations == 20 and _error(coarse.vertices, truth) < 0.5 * _error(start, truth)
    depth_only = sft.Observation(rgb=torch.zeros_like(obs.rgb), depth=obs.depth, normals=obs.normals, mask=obs.mask,
                                 camera=obs.camera, has_rgb=False)
    result = refine(depth_only, t, start, RefineSettings(optimizer="lbfgs", iterations=20))
    assert not result.used_colour and result.history[-1]["rgb"] == 0.0
    assert _error(result.vertices, truth) < 0.5 * _error(start, truth)


def test_smoothing_basis_against_the_laplacian():
    from sft.refine.refine import smoothing_basis

    t = sft.Template.grid(2.0, 3.0, 4, 5)
    m = smoothing_basis(t, 0.7, dtype=torch.float64)
    # the graph Laplacian written out edge by edge
    lap = torch.zeros(t.num_verts, t.num_verts, dtype=torch.float64)
    for i, j in t.edges.tolist():
        lap[i, i] += 1
        lap[j, j] += 1
        lap[i, j] -= 1
        lap[j, i] -= 1
    eye = torch.eye(t.num_verts, dtype=torch.float64)
    torch.testing.assert_close(m @ m.T @ (eye + 0.7 * lap), eye, rtol=0, atol=1e-12)
    # a constant offset is not smoothed away: (I + c L) 1 = 1, so M M^T 1 = 1
    ones = torch.ones(t.num_verts, dtype=torch.float64)
    torch.testing.assert_close(m @ (m.T @ ones), ones, rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="weight must be > 0"):
        smoothing_basis(t, 0.0)


def test_preconditioned_lbfgs(setup):
    """The smoothing metric starts from the same objective (z = 0 is the start), improves on the
    start, and reaches at least the plain L-BFGS fit's loss in the same iterations from a flat
    sheet; it needs L-BFGS."""
    t, truth, obs = setup
    start = t.verts + torch.tensor([0.0, 0.0, 0.25])
    plain = refine(obs, t, start, RefineSettings(optimizer="lbfgs", iterations=15, patience=10**6))
    smooth = refine(obs, t, start, RefineSettings(optimizer="lbfgs", iterations=15, patience=10**6, precondition=0.5))
    assert smooth.history[0] == pytest.approx(plain.history[0], rel=1e-6, abs=1e-9)
    assert smooth.history[-1]["total"] < 0.5 * smooth.history[0]["total"]
    assert smooth.history[-1]["total"] <= plain.history[-1]["total"]
    assert _error(smooth.vertices, truth) < 0.5 * _error(start, truth)
    assert not torch.equal(smooth.vertices, plain.vertices)
    with pytest.raises(sft.InputError, match=r"refine.precondition \(0.5\) sets L-BFGS's metric; it needs "
                                             r"refine.optimizer='lbfgs', got 'adam' \(set refine.precondition=0 for Adam\)"):
        RefineSettings(precondition=0.5)
    with pytest.raises(sft.InputError, match="refine.precondition must be"):
        RefineSettings(optimizer="lbfgs", precondition=-1.0)
    s = RefineSettings(optimizer="lbfgs", precondition=0.5)
    assert RefineSettings.from_dict(s.to_dict()) == s
