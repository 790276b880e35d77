from __future__ import annotations

import pytest
import torch

import sft
from sft.refine import LossWeights, RefineSettings, refine, refinement_losses
from sft.render.splat import SplatSettings, splat


def _terms(t, obs, verts):
    from sft.pointcloud import observed_points

    rendered = splat(verts[None], t.faces, obs.camera, uvs=t.uvs, texture=t.texture_tensor())
    images = {"rgb": obs.rgb[None], "depth": obs.depth[None], "normals": obs.normals[None], "mask": obs.mask[None]}
    surface = verts[t.faces].mean(1)[None]
    return refinement_losses(verts[None], rendered, images, observed_points(obs).points[None], surface, faces=t.faces,
                             edges=t.edges, rest_lengths=t.rest_edge_lengths, scale=t.shorter_side)


def test_losses_smallest_at_the_truth(setup):
    from sft.refine.losses import term_names

    t, truth, obs = setup
    at_truth = _terms(t, obs, truth)
    assert tuple(at_truth) == term_names()
    moved = _terms(t, obs, truth + torch.tensor([0.05, 0.0, 0.08]))
    for name in ("depth", "silhouette", "chamfer", "rgb"):
        assert float(at_truth[name]) < float(moved[name]), name
    assert float(at_truth["table"]) == 0.0 and float(at_truth["depth"]) < 1e-4
    assert float(_terms(t, obs, t.verts)["edge"]) == pytest.approx(0.0, abs=1e-10)


def test_gradcheck_losses():
    camera = sft.Camera.look_at(eye=(0.1, -0.2, 3.0), target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), width=10, height=10, fov_deg=40.0).to(dtype=torch.float64)
    t = sft.Template.grid(1.0, 1.0, 3, 3, texture_px_per_unit=8)
    images = {"rgb": torch.rand(1, 3, 10, 10, dtype=torch.float64), "depth": torch.full((1, 1, 10, 10), 3.0, dtype=torch.float64),
              "normals": torch.nn.functional.normalize(torch.rand(1, 3, 10, 10, dtype=torch.float64), dim=1),
              "mask": torch.ones(1, 1, 10, 10, dtype=torch.bool)}
    observed = torch.rand(1, 7, 3, dtype=torch.float64)
    settings = SplatSettings(subdivision=2, tau=1e6)  # see test_splat.test_gradcheck
    tex = t.texture_tensor(dtype=torch.float64)

    def fn(v):
        rendered = splat(v, t.faces, camera, uvs=t.uvs.double(), texture=tex, settings=settings)
        terms = refinement_losses(v, rendered, images, observed, v[:, t.faces].mean(2), faces=t.faces, edges=t.edges,
                                  rest_lengths=t.rest_edge_lengths.double(), scale=1.0)
        return torch.stack(list(terms.values()))

    # off the flat grid (a flat grid's Laplacian is 0, where its norm has a kink), partly below the table
    bumps = 0.05 * torch.randn(t.num_verts, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    v = (t.verts.double() * 1.1 + bumps + torch.tensor([0.01, -0.02, -0.02], dtype=torch.float64))[None].requires_grad_()
    assert torch.autograd.gradcheck(fn, (v,), eps=1e-6, atol=1e-5)


def test_recovers_a_small_bend(setup):
    t, truth, obs = setup
    start = t.verts + torch.tensor([0.0, 0.0, 0.25])  # flat, at the right height
    before = float((start - truth).norm(dim=-1).mean())
    result = refine(obs, t, start, RefineSettings(iterations=150))
    after = float((result.vertices - truth).norm(dim=-1).mean())
    assert after < 0.4 * before
    assert len(result.history) == result.iterations and result.history[-1]["total"] < result.history[0]["total"]


def test_coarse_to_fine(setup):
    t, truth, obs = setup
    start = t.verts + torch.tensor([0.0, 0.0, 0.25])
    result = refine(obs, t, start, RefineSettings(iterations=60, coarse_fraction=0.5))
    assert result.iterations == 60 or result.converged
    assert float((result.vertices - truth).norm(dim=-1).mean()) < float((start - truth).norm(dim=-1).mean())


def test_without_depth_uses_rgb_and_silhouette(setup):
    t, truth, obs = setup
    no_depth = sft.Observation(rgb=obs.rgb, depth=torch.zeros_like(obs.depth), normals=obs.normals, mask=obs.mask, camera=obs.camera)
    result = refine(no_depth, t, t.verts + torch.tensor([0.0, 0.0, 0.25]), RefineSettings(iterations=20))
    assert not result.used_depth and result.history[-1]["chamfer"] == 0.0 and torch.isfinite(result.vertices).all()


def test_exception(setup):
    t, truth, obs = setup
    with pytest.raises(ValueError, match=r"init_vertices must have shape \(117, 3\)"):
        refine(obs, t, truth[:5])
    empty = sft.Observation(rgb=obs.rgb, depth=obs.depth, normals=obs.normals, mask=torch.zeros_like(obs.mask), camera=obs.camera)
    with pytest.raises(ValueError, match="mask is empty"):
        refine(empty, t, truth)
    with pytest.raises(ValueError, match="weights must be a LossWeights or one of"):
        refine(obs, t, truth, RefineSettings(weights="fancy"))
    assert isinstance(LossWeights().to_dict(), dict)


@pytest.mark.slow
def test_fit_optimize_on_the_example(tmp_path):
    from click.testing import CliRunner

    from sft_cli.main import cli

    res = CliRunner().invoke(cli, ["fit", "--example", "towel-fold", "--method", "optimize", "--out", str(tmp_path / "f")])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "f" / "loss_curve.png").stat().st_size > 1000
    import json

    record = json.loads((tmp_path / "f" / "result.json").read_text())
    icp = sft.fit(sft.Observation.load(sft.example_path("towel-fold")), method="rigid-icp")
    truth = sft.Template.load(sft.example_path("towel-fold") / "gt_mesh.obj").verts
    assert record["mean_vertex_error"] < float((icp.vertices - truth).norm(dim=-1).mean())


def _exact_matches(t, verts, n=30, seed=0):
    """n texture matches whose observed points lie exactly on the surface ``verts``."""
    import numpy as np

    from sft.geometry.correspondences import Matches

    rng = np.random.default_rng(seed)
    faces = rng.integers(0, len(t.faces), n)
    bary = rng.dirichlet(np.ones(3), n)
    points = np.einsum("mk,mkd->md", bary, verts.double().numpy()[t.faces.numpy()[faces]])
    return Matches(np.zeros((n, 2)), faces, bary, points, np.zeros(n, bool))


def test_landmark_term_against_a_loop(setup):
    t, truth, obs = setup
    matches = _exact_matches(t, truth, n=12)
    corners = t.faces[torch.as_tensor(matches.faces)]
    bary = torch.as_tensor(matches.bary, dtype=torch.float32)
    points = torch.as_tensor(matches.points, dtype=torch.float32)
    verts = truth + 0.1 * torch.randn(truth.shape, generator=torch.Generator().manual_seed(0))
    rendered = splat(verts[None], t.faces, obs.camera, uvs=t.uvs, texture=t.texture_tensor())
    images = {"rgb": obs.rgb[None], "depth": obs.depth[None], "normals": obs.normals[None], "mask": obs.mask[None]}
    sigma, s = 0.07, t.shorter_side
    terms = refinement_losses(verts[None], rendered, images, None, None, faces=t.faces, edges=t.edges,
                              rest_lengths=t.rest_edge_lengths, scale=s, landmarks=(corners, bary, points[None]),
                              landmark_sigma=sigma)
    expected = 0.0
    for m in range(12):
        p = sum(float(bary[m, k]) * verts[int(corners[m, k])] for k in range(3))
        r2 = float(((p - points[m]) ** 2).sum()) / s**2
        expected += r2 * sigma**2 / (r2 + sigma**2) / 12
    assert float(terms["landmarks"]) == pytest.approx(expected, rel=1e-5)
    # A match far beyond sigma costs at most sigma^2 and barely pulls.
    far = verts.clone().requires_grad_()
    rendered = splat(far[None], t.faces, obs.camera, uvs=t.uvs, texture=t.texture_tensor())
    wild = points.clone()
    wild[0] += 100.0
    out = refinement_losses(far[None], rendered, images, None, None, faces=t.faces, edges=t.edges,
                            rest_lengths=t.rest_edge_lengths, scale=s, landmarks=(corners[:1], bary[:1], wild[None, :1]),
                            landmark_sigma=sigma)
    out["landmarks"].backward()
    assert float(out["landmarks"].detach()) <= sigma**2 and float(far.grad.norm()) < 1e-4
    none = refinement_losses(verts[None], rendered, images, None, None, faces=t.faces, edges=t.edges,
                             rest_lengths=t.rest_edge_lengths, scale=s)
    assert float(none["landmarks"]) == 0.0


def test_gradcheck_landmark_term():
    t = sft.Template.grid(1.0, 1.0, 3, 3, texture_px_per_unit=8)
    camera = sft.Camera.look_at(eye=(0.1, -0.2, 3.0), target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), width=8, height=8, fov_deg=40.0).to(dtype=torch.float64)
    images = {"rgb": torch.zeros(1, 3, 8, 8, dtype=torch.float64), "depth": torch.zeros(1, 1, 8, 8, dtype=torch.float64),
              "normals": torch.zeros(1, 3, 8, 8, dtype=torch.float64), "mask": torch.zeros(1, 1, 8, 8, dtype=torch.bool)}
    g = torch.Generator().manual_seed(0)
    corners = t.faces[:5]
    bary = torch.distributions.Dirichlet(torch.ones(3, dtype=torch.float64)).sample((5,))
    points = torch.rand(1, 5, 3, dtype=torch.float64, generator=g)
    rendered = splat(t.verts.double()[None], t.faces, camera, uvs=t.uvs.double(), texture=t.texture_tensor(dtype=torch.float64))

    def fn(v):
        return refinement_losses(v, rendered, images, None, None, faces=t.faces, edges=t.edges,
                                 rest_lengths=t.rest_edge_lengths.double(), scale=1.3, landmarks=(corners, bary, points),
                                 landmark_sigma=0.2)["landmarks"]

    v = (t.verts.double() + 0.1 * torch.randn(t.num_verts, 3, dtype=torch.float64, generator=g))[None].requires_grad_()
    assert torch.autograd.gradcheck(fn, (v,), eps=1e-6, atol=1e-7)


def test_landmarks_stop_the_sliding(setup):
    """Started slid along the cloth by a tenth of its length, the pixel terms undo the slide slowly
    (the surface is matched, only the texture says that the wrong part of the cloth is there); with
    the landmarks, 150 steps recover it."""
    t, truth, obs = setup
    matches = _exact_matches(t, truth, n=30)
    start = truth.clone()
    start[:, 1] += 0.3
    start[:, 2] = 0.25 * torch.cos(1.2 * start[:, 1]) + 0.25
    errors = {}
    for name, m in (("without", None), ("with", matches)):
        result = refine(obs, t, start, RefineSettings(iterations=150), matches=m)
        errors[name] = float((result.vertices - truth).norm(dim=-1).mean())
    before = float((start - truth).norm(dim=-1).mean())
    assert errors["with"] < 0.1 * before and errors["with"] < 0.5 * errors["without"], errors


def test_best_start_picks_the_right_start(setup):
    from sft.classical.folds import symmetric_relabelings
    from sft.pipeline.starts import StartSearch, best_start

    t, truth, obs = setup
    wrong = symmetric_relabelings(truth, t)  # the same surface, the texture turned round
    near = truth + torch.tensor([0.03, -0.02, 0.01])
    starts = wrong + [near]
    k, initial, short = best_start(obs, t, starts, search=StartSearch(keep=4, iterations=10))
    assert k == len(starts) - 1 and len(initial) == 4 and set(short) == {0, 1, 2, 3}
    k_half, _, _ = best_start(obs, t, starts, search=StartSearch(keep=4, iterations=10, half_resolution=True))
    assert k_half == len(starts) - 1  # the same choice on the half-resolution images
    k, _, short = best_start(obs, t, starts, search=StartSearch(keep=1, iterations=5))
    assert k == 0 and list(short) == [0]  # the first start is always refined
    assert best_start(obs, t, [near])[0] == 0
    with pytest.raises(sft.InputError, match="at least one"):
        best_start(obs, t, [])
    with pytest.raises(sft.InputError, match="search.keep must be an integer >= 1, got 0"):
        StartSearch(keep=0)
    with pytest.raises(sft.InputError, match=r"search.left_out: unknown term\(s\) \['fancy'\]"):
        StartSearch(left_out=("fancy",))


def test_landmark_options_are_checked(setup):
    t, truth, obs = setup
    with pytest.raises(ValueError, match="landmark_sigma"):
        refine(obs, t, truth, RefineSettings(iterations=1, landmark_sigma=(0.1, 0.0)))
    with pytest.raises(ValueError, match="landmark_anneal"):
        refine(obs, t, truth, RefineSettings(iterations=1, landmark_anneal=0.0))


def test_no_plateau_stop_while_the_objective_changes(setup):
    """With an improvement no step can reach (half the loss), the plateau stop comes ``patience``
    steps after the first step that is compared: the first one without landmarks, the end of the
    landmark scale's fall (30% of 40 steps: step 11) with them, the end of the wide terms' fade
    (at 25 of 40) when that comes later."""
    t, truth, obs = setup
    start = truth + torch.tensor([0.05, -0.03, 0.02])
    matches = _exact_matches(t, truth, n=20)
    common = dict(iterations=40, patience=3, min_improvement=0.5)
    assert refine(obs, t, start, RefineSettings(**common)).iterations == 4
    assert refine(obs, t, start, RefineSettings(**common), matches=matches).iterations == 11 + 4
    faded = refine(obs, t, start, RefineSettings(weights="wide", wide_until=25 / 40, **common), matches=matches)
    assert faded.iterations == 25 + 4 and faded.converged and len(faded.history) == 29


def test_terms_are_the_weights_fields():
    """Every term has a weight and every weight a term; refinement_losses reports them in TERMS' order."""
    import dataclasses

    from sft.refine.losses import TERMS, term_names

    assert len(term_names()) == len(set(term_names()))
    assert set(term_names()) == {f.name for f in dataclasses.fields(LossWeights)}
    assert {t.schedule for t in TERMS} <= {"constant", "anneal", "fade"}
    with pytest.raises(sft.InputError, match="schedule of term 'x' must be one of"):
        sft.refine.LossTerm("x", lambda inputs: None, schedule="sometimes")


def test_lazy_terms_are_not_computed_at_weight_zero(monkeypatch, setup):
    """A lazy term whose weight x schedule is 0 reads 0 and is never called; at a positive weight it is."""
    import sft.refine.losses as losses

    t, truth, obs = setup
    calls = []
    probe = losses.LossTerm("probe", lambda inputs: calls.append(1) or inputs.verts.sum() * 0 + 7.0, lazy=True)
    monkeypatch.setattr(losses, "TERMS", losses.TERMS + (probe,))
    rendered = splat(truth[None], t.faces, obs.camera, uvs=t.uvs, texture=t.texture_tensor())
    images = {"rgb": obs.rgb[None], "depth": obs.depth[None], "normals": obs.normals[None], "mask": obs.mask[None]}
    inputs = losses.TermInputs(truth[None], rendered, images, None, None, t.faces, t.edges, t.rest_edge_lengths, t.shorter_side)
    off = losses.evaluate_terms(inputs, {"probe": 0.0})
    assert float(off["probe"]) == 0.0 and not calls
    on = losses.evaluate_terms(inputs, {"probe": 2.0})
    assert float(on["probe"]) == 7.0 and calls == [1]


def test_plateau_stops_patience_steps_after_the_fixed_objective():
    from sft.refine.refine import _Plateau

    init = torch.zeros(4, 3)
    plateau = _Plateau(init, fixed_from=3, patience=2, min_improvement=0.1)
    values = [5.0, 4.0, 3.0, 2.0, 1.95, 1.9, 1.85]  # fixed from step 3; then no 10% improvement
    stops = [plateau.update(it, v, torch.full((1, 4, 3), float(it))) for it, v in enumerate(values)]
    assert stops == [False, False, False, False, False, True, True]
    assert plateau.best == 2.0 and torch.equal(plateau.best_verts, torch.full((4, 3), 3.0))


def test_objective_fixed_from(setup):
    """The plateau count starts after the landmark scale's fall and the faded terms' end."""
    from sft.refine.refine import _prepare

    t, truth, obs = setup
    matches = _exact_matches(t, truth, n=20)
    assert _prepare(obs, t, RefineSettings(iterations=40), None).fixed_from == 0
    assert _prepare(obs, t, RefineSettings(iterations=40), matches).fixed_from == int(0.3 * 39)
    wide = RefineSettings(iterations=40, weights="wide", wide_until=0.75, flow_every=0)
    assert _prepare(obs, t, wide, matches).fixed_from == 30  # rgb_coarse fades, even without flow
    same_sigma = RefineSettings(iterations=40, landmark_sigma=(0.1, 0.1))
    assert _prepare(obs, t, same_sigma, matches).fixed_from == 0
    assert _prepare(obs, t, RefineSettings(iterations=40, coarse_fraction=0.5), None).fixed_from == 20


def test_start_score_formula():
    from sft.pipeline.starts import StartSearch, start_score

    step = {"total": 10.0, "rgb": 2.0, "flow": 0.01, "depth": 1.0}
    wide = RefineSettings(weights="wide")
    w = wide.loss_weights
    assert start_score(step, wide, StartSearch()) == pytest.approx(10.0 - w.flow * 0.01 + (1.0 - w.rgb) * 2.0)
    assert start_score(step, wide, StartSearch(left_out=(), texture_weight=0.0)) == 10.0
    assert start_score(step, wide, StartSearch(left_out=("flow", "depth"), texture_weight=0.0)) == pytest.approx(
        10.0 - w.flow * 0.01 - w.depth * 1.0)
