"""``refine_steps``: :func:`refine` one step at a time, the same refinement in the end."""

from __future__ import annotations

import pytest
import torch

import sft
from sft.refine import RefineSettings, refine, refine_steps


@pytest.mark.parametrize("settings", [
    RefineSettings(iterations=7),
    RefineSettings(optimizer="lbfgs", iterations=17, precondition=0.5, coarse_fraction=0.3),
    RefineSettings(optimizer="lbfgs", iterations=40, patience=5, min_improvement=0.05),
], ids=["adam", "lbfgs-smoothing-coarse", "lbfgs-plateau"])
def test_the_steps_end_in_refines_result(setup, settings):
    t, truth, obs = setup
    start = truth + torch.tensor([0.05, -0.04, 0.02])
    alone = refine(obs, t, start, settings)
    steps = list(refine_steps(obs, t, start, settings))
    *middle, last = steps
    assert last.result is not None and all(step.result is None for step in middle)
    assert torch.equal(last.result.vertices, alone.vertices) and torch.equal(last.vertices, alone.vertices)
    assert last.result.history == alone.history
    assert (last.iterations, last.evaluations) == (alone.iterations, alone.evaluations)
    # one step per L-BFGS phase (or Adam iteration), each further on than the one before
    stride = settings.lbfgs_phase if settings.optimizer == "lbfgs" else 1
    assert len(middle) == -(-alone.iterations // stride) - 1
    assert [s.iterations for s in middle] == list(range(stride, alone.iterations, stride))
    assert all(a.evaluations < b.evaluations for a, b in zip(middle + [last], middle[1:] + [last]))
    # the estimate so far: the start while the schedule changes, then the best iterate so far
    assert all(step.vertices.shape == start.shape for step in middle)
    moved = [step for step in middle if not torch.equal(step.vertices, start)]
    assert moved and moved == middle[len(middle) - len(moved):]  # once it moves it does not go back
    err = lambda v: float((v - truth).norm(dim=-1).mean())  # noqa: E731
    assert err(middle[-1].vertices) < err(start)


def test_closing_the_steps_abandons_the_refinement(setup):
    t, truth, obs = setup
    steps = refine_steps(obs, t, truth + 0.03, RefineSettings(optimizer="lbfgs", iterations=20))
    first = next(steps)
    assert first.result is None and first.iterations == 5 and first.evaluations > 0
    steps.close()
    with pytest.raises(StopIteration):
        next(steps)


def test_bad_input_is_refused_when_the_steps_are_made(setup):
    t, truth, obs = setup
    with pytest.raises(sft.InputError, match="init_vertices must have shape"):
        refine_steps(obs, t, truth[:-1], RefineSettings(iterations=3))
    with pytest.raises(sft.InputError, match="settings must be a RefineSettings"):
        refine_steps(obs, t, truth, {"iterations": 3})
