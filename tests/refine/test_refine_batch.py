"""``refine_batch``: several starts at once, each as :func:`refine` would refine it alone."""

from __future__ import annotations

import importlib
import threading

import pytest
import torch

import sft
from sft.refine import RefineSettings, refine, refine_batch

refine_module = importlib.import_module("sft.refine.refine")  # the module, which its function's name hides


def _starts(t, truth, seeds=(0, 1, 2)):
    """The truth shifted, bent the other way, and randomly disturbed (seeded)."""
    from sft.classical.folds import symmetric_relabelings

    out = [truth + torch.tensor([0.05, -0.04, 0.02]), symmetric_relabelings(truth, t)[0]]
    for seed in seeds:
        noise = torch.randn(truth.shape, generator=torch.Generator().manual_seed(seed))
        out.append(truth + 0.04 * noise)
    flat = t.verts.clone()
    flat[:, 2] = 0.3
    return out + [flat]


@pytest.mark.parametrize("settings", [
    RefineSettings(iterations=12),
    RefineSettings(optimizer="lbfgs", iterations=17, precondition=0.5, coarse_fraction=0.3),
    RefineSettings(optimizer="lbfgs", iterations=40, patience=5, min_improvement=0.05),
], ids=["adam", "lbfgs-smoothing-coarse", "lbfgs-plateau"])
def test_each_start_as_alone(setup, settings):
    t, truth, obs = setup
    starts = _starts(t, truth)
    batch = refine_batch(obs, t, starts, settings)
    assert len(batch) == len(starts)
    for start, together in zip(starts, batch):
        alone = refine(obs, t, start, settings)
        assert together.iterations == alone.iterations and together.evaluations == alone.evaluations
        assert together.converged == alone.converged and len(together.history) == len(alone.history)
        torch.testing.assert_close(together.vertices, alone.vertices, atol=1e-5, rtol=0)
        assert together.history[-1]["total"] == pytest.approx(alone.history[-1]["total"], rel=1e-5, abs=1e-9)
    if settings.optimizer == "lbfgs":
        # The starts' line searches took different numbers of evaluations: the lockstep was uneven.
        assert len({r.evaluations for r in batch}) > 1
    if settings.patience == 5:
        assert len({r.iterations for r in batch}) > 1  # and some stopped before others


def test_one_start_in_a_batch_is_refine(setup):
    t, truth, obs = setup
    start = _starts(t, truth)[0]
    s = RefineSettings(optimizer="lbfgs", iterations=10)
    (together,) = refine_batch(obs, t, start[None], s)
    assert torch.equal(together.vertices, refine(obs, t, start, s).vertices)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_batched_start_search_chooses_as_sequential(setup, seed):
    from sft.pipeline.hybrid import HybridSettings
    from sft.pipeline.starts import StartSearch, best_start

    t, truth, obs = setup
    starts = _starts(t, truth, seeds=(seed, seed + 10, seed + 20))
    starts = [starts[-1 - seed]] + [s for i, s in enumerate(starts) if i != len(starts) - 1 - seed]
    refine_settings = HybridSettings().refine.replace(max_points=300)
    search = StartSearch(keep=4, iterations=10)
    k_seq, initial_seq, short_seq = best_start(obs, t, starts, refine_settings=refine_settings,
                                               search=search.replace(batch=False))
    k_bat, initial_bat, short_bat = best_start(obs, t, starts, refine_settings=refine_settings, search=search)
    assert k_bat == k_seq
    assert initial_bat == pytest.approx(initial_seq, rel=1e-5)
    assert set(short_bat) == set(short_seq) and len(short_bat) == 4
    assert [short_bat[k] for k in short_seq] == pytest.approx(list(short_seq.values()), rel=1e-4)


def test_bad_input(setup):
    t, truth, obs = setup
    with pytest.raises(sft.InputError, match="at least one start, got none"):
        refine_batch(obs, t, [])
    with pytest.raises(sft.InputError, match=r"must have shape \(B, V, 3\).*got shape \(117, 3\)"):
        refine_batch(obs, t, truth)
    with pytest.raises(sft.InputError, match=r"init_vertices must have shape \(117, 3\), got \(5, 3\)"):
        refine_batch(obs, t, [truth, truth[:5]])
    with pytest.raises(sft.InputError, match="settings must be a RefineSettings"):
        refine_batch(obs, t, [truth], {"iterations": 3})


def _fail_at(monkeypatch, call: int, error: BaseException) -> list:
    """Make the refinement's ``call``-th render raise ``error``; the list counts the renders."""
    real, calls = refine_module.splat, []

    def failing(*args, **kwargs):
        calls.append(1)
        if len(calls) == call:
            raise error
        return real(*args, **kwargs)

    monkeypatch.setattr(refine_module, "splat", failing)
    return calls


@pytest.mark.parametrize("error", [RuntimeError("render failed"), KeyboardInterrupt()], ids=["error", "interrupt"])
def test_a_failure_mid_line_search_is_raised_and_no_thread_is_left(setup, monkeypatch, error):
    t, truth, obs = setup
    calls = _fail_at(monkeypatch, 4, error)
    before = threading.active_count()
    with pytest.raises(type(error)):
        refine_batch(obs, t, _starts(t, truth)[:3], RefineSettings(optimizer="lbfgs", iterations=10))
    assert len(calls) == 4 and threading.active_count() == before


@pytest.mark.parametrize("robust", [None, "huber"])
def test_batched_terms_are_each_mesh_alone(setup, robust):
    """Every term of a batch of three meshes (each with its own flow correspondences and surface
    weights, shared landmarks, prior and edge weights) equals the term of each mesh alone."""
    from sft.pointcloud import observed_points
    from sft.refine.losses import TERMS, RobustSettings, TermInputs, evaluate_terms
    from sft.render.splat import splat

    t, truth, obs = setup
    verts = torch.stack(_starts(t, truth)[2:5])  # (3, V, 3)
    rendered = splat(verts, t.faces, obs.camera, uvs=t.uvs, texture=t.texture_tensor())
    images = {"rgb": obs.rgb[None], "depth": obs.depth[None], "normals": obs.normals[None], "mask": obs.mask[None],
              "edge_weight": torch.rand(1, 1, obs.height, obs.width, generator=torch.Generator().manual_seed(1))}
    g = torch.Generator().manual_seed(2)
    faces = t.faces.long()

    def correspondences(n):
        pick = torch.randint(0, len(faces), (n,), generator=g)
        bary = torch.rand(n, 3, generator=g)
        return faces[pick], bary / bary.sum(1, keepdim=True), truth[faces[pick]].mean(1)[None] + 0.01

    flows = [correspondences(n) for n in (5, 9, 3)]
    surface = verts[:, t.faces].mean(2)
    weights = (torch.rand(3, surface.shape[1], generator=g) > 0.2).float()
    rs = None if robust is None else RobustSettings(kind=robust, chamfer=0.02, depth=0.01)

    def inputs(idx):
        one = type(rendered)(*(getattr(rendered, f)[idx] for f in ("rgb", "depth", "normals", "silhouette", "weight")))
        return TermInputs(verts[idx], one, images, observed_points(obs).points[None], surface[idx], t.faces, t.edges,
                          t.rest_edge_lengths, t.shorter_side, landmarks=correspondences(7), landmark_sigma=0.1,
                          flow=[flows[i] for i in range(3)][idx] if isinstance(idx, slice) else flows[idx],
                          surface_weights=weights[idx], prior=truth[None], robust=rs)

    factors = {term.name: 1.0 for term in TERMS}
    g.manual_seed(3)
    together = evaluate_terms(inputs(slice(0, 3)), factors)
    for i in range(3):
        g.manual_seed(3)  # the same landmarks
        alone = evaluate_terms(inputs(slice(i, i + 1)), factors)
        for name in together:
            assert together[name].shape == (3,)
            torch.testing.assert_close(together[name][i], alone[name][0], rtol=1e-5, atol=1e-8, msg=name)
    assert all(float(together[name].abs().max()) > 0 for name in ("rgb", "chamfer", "flow", "landmarks", "temporal"))


def test_neutral_holes_each_start_as_alone(setup):
    """With a depth hole and neutral holes, each start's surface weights are its own: the batch
    gives each start what it gets alone."""
    t, truth, obs = setup
    depth = obs.depth.clone()
    depth[0, 20:40, 20:40] = 0.0
    holed = sft.Observation(rgb=obs.rgb, depth=depth, normals=obs.normals, mask=obs.mask, camera=obs.camera)
    s = RefineSettings(optimizer="lbfgs", iterations=8, neutral_holes=True)
    starts = _starts(t, truth)[:3]
    for start, together in zip(starts, refine_batch(holed, t, starts, s)):
        alone = refine(holed, t, start, s)
        torch.testing.assert_close(together.vertices, alone.vertices, atol=1e-5, rtol=0)
        assert together.evaluations == alone.evaluations
