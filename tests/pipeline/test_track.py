"""The tracker: analytic sequences (a rigidly moving sheet, a rolling fold), warm against cold
starts, re-initialisation, the bad inputs, `sft track` and its resume."""

from __future__ import annotations

import math
import shutil

import numpy as np
import pytest
import torch
from click.testing import CliRunner

import sft
from sft.pipeline.hybrid import HybridSettings
from sft.pipeline.track import TrackSettings, sequence_folders, track
from sft.refine.gauss_newton import GaussNewtonSettings, gauss_newton
from sft.refine.refine import refine
from sft.render import render_template

# The first frame (and a re-initialisation) by a short hybrid: these tests are about what follows.
QUICK = TrackSettings(first=HybridSettings(refine=HybridSettings().refine.replace(iterations=10), starts="network"))


@pytest.fixture(scope="module")
def sheet():
    """(template, camera, observe): a 2 x 3 textured sheet seen obliquely at 64 x 64; ``observe(v)``
    renders vertices ``v`` exactly into an observation."""
    t = sft.Template.grid(2.0, 3.0, 9, 13, texture_px_per_unit=48)
    camera = sft.Camera.look_at(eye=(0.3, -3.5, 5.0), target=(0.0, 0.0, 0.2), width=64, height=64, fov_deg=45.0)

    def observe(v, cam=camera):
        r = render_template(t, cam, v)
        return sft.Observation(rgb=r.rgb[0], depth=r.depth[0], normals=r.normals[0], mask=r.mask[0], camera=cam)

    return t, camera, observe


def rigid(t, k: int) -> torch.Tensor:
    """Frame ``k`` of the flat sheet sliding and turning on the table (0.064 per frame)."""
    a = 0.03 * k
    rot = torch.tensor([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
    return t.verts @ rot.T + torch.tensor([0.06 * k, 0.0, 0.02])


def rolling(t, k: int, radius: float = 0.5) -> torch.Tensor:
    """Frame ``k`` of the sheet's far end rolling up onto a cylinder of ``radius`` (an isometry:
    arc length along y is kept), the roll's start moving 0.1 per frame."""
    v = t.verts.clone()
    y0 = 1.3 - 0.1 * k
    y = v[:, 1]
    theta = ((y - y0) / radius).clamp(min=0.0)
    v[:, 1] = torch.where(y > y0, y0 + radius * torch.sin(theta), y)
    v[:, 2] = torch.where(y > y0, radius * (1.0 - torch.cos(theta)), torch.zeros_like(y)) + 0.02
    return v


def _errors(results, truth):
    return [float((r.vertices - v).norm(dim=-1).mean()) for r, v in zip(results, truth)]


@pytest.mark.parametrize("solver", ["gauss-newton", "render"])
@pytest.mark.parametrize("motion", [rigid, rolling])
def test_tracks_an_analytic_sequence(sheet, motion, solver):
    t, _, observe = sheet
    truth = [motion(t, k) for k in range(7)]
    results = list(track([observe(v) for v in truth[1:]], t, QUICK.replace(solver=solver), previous=[truth[0]]))
    errors = _errors(results, truth[1:])
    drift = [float((truth[k + 1] - truth[0]).norm(dim=-1).mean()) for k in range(6)]
    # within 2% of the shorter side on every frame, while the sheet moves up to 0.38 away (the
    # rolling end: 0.073 on the mean, more than 2.5 times the largest frame error)
    assert max(errors) < 0.04, errors
    assert drift[-1] > 2.5 * max(errors)
    assert not any(r.info["reinitialised"] for r in results)
    assert [r.info["frame"] for r in results] == list(range(6))
    assert all(r.method == "track" and r.info["evaluations"] > 0 for r in results)


def test_the_best_overlapping_damping_is_refined(sheet):
    """With ``dampings``, the prediction whose silhouette overlaps the frame most is refined: the
    sheet sliding steadily is followed by the full last step, against a default of none."""
    from sft.pipeline.track import _choose_prediction
    from sft.render.raycast import raycast_hits

    t, _, observe = sheet
    truth = [rigid(t, 3 * k) for k in range(3)]
    obs = observe(truth[2])
    s = QUICK.replace(damping=0.0, dampings=(0.5, 1.0))
    prediction, share, overlap, hits = _choose_prediction(obs, t, truth[1], truth[0], s)
    assert share == 1.0 and torch.allclose(prediction, 2 * truth[1] - truth[0]) and overlap > 0.95
    # the chosen prediction's own ray hits, which its refinement starts from
    np.testing.assert_array_equal(hits.face_ids, raycast_hits(prediction, t.faces, obs.camera).face_ids)
    # a sheet that stopped: the default's (no step) wins
    _, share, _, _ = _choose_prediction(observe(truth[1]), t, truth[1], truth[0], s)
    assert share == 0.0
    # no velocity yet: the last estimate, no share
    prediction, share, _, _ = _choose_prediction(obs, t, truth[1], None, s)
    assert share is None and torch.equal(prediction, truth[1])
    results = list(track([observe(v) for v in truth[1:]], t, s, previous=[truth[0]]))
    assert results[1].info["damping"] == 1.0
    with pytest.raises(sft.InputError, match="dampings"):
        QUICK.replace(dampings=(1.5,))


def test_warm_start_needs_fewer_steps_than_cold(sheet):
    t, _, observe = sheet
    truth = [rolling(t, k) for k in (4, 5)]
    obs = observe(truth[1])
    s = TrackSettings().refine
    err = lambda v: float((v - truth[1]).norm(dim=-1).mean())  # noqa: E731
    warm = err(refine(obs, t, truth[0], s.replace(iterations=5), prior=truth[0]).vertices)
    cold = err(refine(obs, t, t.verts + torch.tensor([0.0, 0.0, 0.02]), s.replace(iterations=20)).vertices)
    assert warm < 0.015 and cold > warm  # 5 warm steps beat 20 cold ones
    # the Gauss-Newton solver likewise: 4 steps from the last frame against 12 from the flat sheet
    warm = err(gauss_newton(obs, t, truth[0], GaussNewtonSettings(steps=4, max_steps=4), prior=truth[0]).vertices)
    cold = err(gauss_newton(obs, t, t.verts + torch.tensor([0.0, 0.0, 0.02]), GaussNewtonSettings(steps=12, max_steps=12)).vertices)
    assert warm < 0.015 and cold > 2 * warm


def test_the_solver_is_a_setting():
    assert TrackSettings().solver == "gauss-newton"
    s = TrackSettings().override(["solver=render", "gauss_newton.steps=2"])
    assert s.solver == "render" and s.gauss_newton.steps == 2
    assert TrackSettings.from_dict(s.to_dict()) == s
    with pytest.raises(sft.InputError, match="solver"):
        TrackSettings(solver="newton")
    with pytest.raises(sft.InputError, match="gauss_newton must be a GaussNewtonSettings"):
        TrackSettings(gauss_newton={"steps": 2})


def test_constant_velocity_prediction():
    from sft.pipeline.track import _predict

    last, before = torch.ones(4, 3), torch.zeros(4, 3)
    assert torch.allclose(_predict(last, before, TrackSettings(damping=0.5)), torch.full((4, 3), 1.5))
    assert torch.equal(_predict(last, None, TrackSettings()), last)
    assert torch.equal(_predict(last, before, TrackSettings(motion="static")), last)


def test_reinitialises_on_a_foreign_frame(sheet):
    t, _, observe = sheet
    truth = [rigid(t, k) for k in range(5)]
    other = rolling(t, 8)[:, [1, 0, 2]] + torch.tensor([0.4, 0.2, 0.0])  # another state, turned, elsewhere
    frames = [observe(v) for v in truth[1:3]] + [observe(other)] + [observe(truth[4])]
    results = list(track(frames, t, QUICK, previous=[truth[0]]))
    flags = [r.info["reinitialised"] for r in results]
    assert flags[:2] == [False, False] and flags[2] is True, flags
    assert results[2].info["prediction_iou"] < 0.6 and "prediction's silhouette IoU" in results[2].info["reasons"][0]
    assert "re-initialised" in results[2].message
    assert results[1].info["prediction_iou"] > 0.8
    # a tracked estimate that scores poorly is fitted again too
    strict = QUICK.replace(quality=QUICK.quality.replace(min_silhouette_iou=0.9999))
    results = list(track(frames[:1], t, strict, previous=[truth[0]]))
    assert results[0].info["reinitialised"] and results[0].info["tracked_quality"]["quality"] == "poor"
    assert any("silhouette IoU" in r for r in results[0].info["reasons"])


def test_bad_frames(sheet, tmp_path):
    t, camera, observe = sheet
    frames = [observe(rigid(t, k)) for k in range(3)]
    small = sft.Camera.look_at(eye=(0.3, -3.5, 5.0), target=(0.0, 0.0, 0.2), width=48, height=48, fov_deg=45.0)
    moved = sft.Camera.look_at(eye=(0.5, -3.5, 5.0), target=(0.0, 0.0, 0.2), width=64, height=64, fov_deg=45.0)
    prev = [rigid(t, -1)]
    with pytest.raises(sft.InputError, match=r"frame 1: its images are 48 x 48, the first frame's 64 x 64"):
        list(track([frames[0], observe(rigid(t, 1), small)], t, QUICK, previous=prev))
    with pytest.raises(sft.InputError, match=r"frame 1: its camera pose differs"):
        list(track([frames[0], observe(rigid(t, 1), moved)], t, QUICK, previous=prev))
    with pytest.raises(sft.InputError, match="the sequence is empty"):
        list(track([], t, QUICK))
    broken = tmp_path / "frame_0001"
    broken.mkdir()
    (broken / "depth.png").write_bytes(b"not a png")
    with pytest.raises(sft.InputError, match=r"frame 1 \(.*frame_0001\) failed to load"):
        list(track([frames[0], broken, frames[2]], t, QUICK, previous=prev))
    results = list(track([frames[0], broken, frames[2]], t, QUICK, previous=prev, skip_bad_frames=True))
    assert [r.success for r in results] == [True, False, True]
    assert "failed to load" in results[1].info["skipped"] and results[1].message.startswith("skipped")
    assert float((results[2].vertices - rigid(t, 2)).norm(dim=-1).mean()) < 0.04  # the track goes on
    with pytest.raises(sft.InputError, match="previous must hold at most two estimates"):
        list(track(frames, t, QUICK, previous=[torch.zeros(3, 3)]))


def test_sequence_folders(tmp_path):
    with pytest.raises(sft.InputError, match="not a folder"):
        sequence_folders(tmp_path / "nope")
    with pytest.raises(sft.InputError, match="no frames"):
        sequence_folders(tmp_path)
    for name in ("frame_0002", "frame_0000", "frame_0001", "notes"):
        (tmp_path / name).mkdir()
    assert [p.name for p in sequence_folders(tmp_path)] == ["frame_0000", "frame_0001", "frame_0002"]
    (tmp_path / "frame_0004").mkdir()
    with pytest.raises(sft.InputError, match="frame 3 is missing between frame_0002 and frame_0004"):
        sequence_folders(tmp_path)
    (tmp_path / "frame_0004").rmdir()
    (tmp_path / "x2").mkdir()
    with pytest.raises(sft.InputError, match="frame_0002 and x2 have the same number 2"):
        sequence_folders(tmp_path)


def test_cli_track_writes_and_resumes(sheet, tmp_path):
    import json

    from sft_cli.main import cli

    t, _, observe = sheet
    seq = tmp_path / "seq"
    for k in range(3):
        observe(rigid(t, k)).save(seq / f"frame_{k:04d}")
    t.save(tmp_path / "sheet.obj")
    out = tmp_path / "out"
    args = ["track", str(seq), "--template", str(tmp_path / "sheet.obj"), "--out", str(out),
            "--set", "first.refine.iterations=10", "--set", "first.starts=network"]
    res = CliRunner().invoke(cli, args)
    assert res.exit_code == 0, res.output
    assert "tracked 3 frames" in res.output
    data = np.load(out / "track.npz")
    assert data["vertices"].shape == (3, t.num_verts, 3) and list(data["reinitialised"]) == [True, False, False]
    assert list(data["frames"]) == ["frame_0000", "frame_0001", "frame_0002"]
    assert sorted(p.name for p in (out / "meshes").glob("*.obj")) == ["frame_0000.obj", "frame_0001.obj", "frame_0002.obj"]
    assert (out / "overlay.gif").stat().st_size > 0
    record = json.loads((out / "result.json").read_text())
    assert [f["name"] for f in record["frames"]] == list(data["frames"]) and record["summary"]["frames"] == 3
    assert record["threads"] == torch.get_num_threads()
    # a fourth frame arrives: the run goes on from the third, which it does not fit again
    observe(rigid(t, 3)).save(seq / "frame_0003")
    res = CliRunner().invoke(cli, args + ["--no-overlay"])
    assert res.exit_code == 0, res.output
    again = np.load(out / "track.npz")
    assert np.array_equal(again["seconds"][:3], data["seconds"]) and len(again["seconds"]) == 4
    assert not again["reinitialised"][3]
    assert float(np.linalg.norm(again["vertices"][3] - rigid(t, 3).numpy(), axis=-1).mean()) < 0.04
    # other settings: refused
    res = CliRunner().invoke(cli, args[:-4] + ["--set", "damping=0.2"])
    assert res.exit_code == 2 and "holds a track of other frames" in res.output
    shutil.rmtree(seq / "frame_0002")
    res = CliRunner().invoke(cli, args)
    assert res.exit_code == 2 and "frame 2 is missing between frame_0001 and frame_0003" in res.output


def test_a_still_frame_keeps_the_estimate(sheet):
    t, _, observe = sheet
    truth = [rigid(t, k) for k in range(3)]
    frames = [observe(truth[1]), observe(truth[1]), observe(truth[1]), observe(truth[2])]
    quiet = QUICK.replace(settle=False)
    results = list(track(frames, t, quiet, previous=[truth[0]]))
    assert [r.info["still"] for r in results] == [False, True, True, False]
    assert results[1].info["evaluations"] == 0 and torch.equal(results[1].vertices, results[0].vertices)
    assert float((results[3].vertices - truth[2]).norm(dim=-1).mean()) < 0.04
    off = list(track(frames, t, quiet.replace(still=0.0), previous=[truth[0]]))
    assert not any(r.info["still"] for r in off) and off[1].info["evaluations"] > 0
    # settling: the first still frame refines the resting cloth once, the next ones keep it
    settled = list(track(frames, t, QUICK.replace(settle_evaluations=0), previous=[truth[0]]))
    assert [r.info["settled"] for r in settled] == [False, True, False, False]
    assert settled[1].info["evaluations"] > 0 and settled[2].info["evaluations"] == 0
    assert torch.equal(settled[2].vertices, settled[1].vertices)
    err = lambda r: float((r.vertices - truth[1]).norm(dim=-1).mean())  # noqa: E731
    assert err(settled[1]) <= err(settled[0]) + 1e-3


def test_cli_track_settings():
    import json

    from sft_cli.main import cli

    res = CliRunner().invoke(cli, ["track", "--show-settings", "--set", "refine.iterations=7"])
    assert res.exit_code == 0, res.output
    shown = json.loads(res.output)
    assert shown["refine"]["iterations"] == 7 and TrackSettings.from_dict(shown).refine.iterations == 7
    res = CliRunner().invoke(cli, ["track"])
    assert res.exit_code == 2 and "give SEQUENCE" in res.output
    res = CliRunner().invoke(cli, ["track", "--show-settings", "--set", "motion=teleport"])
    assert res.exit_code == 2 and "motion must be one of" in res.output
    res = CliRunner().invoke(cli, ["track", "--threads", "0", "--show-settings"])
    assert res.exit_code == 2 and "--threads" in res.output and "0 is not in the range" in res.output


def test_still_check_sees_through_sensor_noise(sheet):
    from sft.pipeline.track import _unchanged

    t, _, observe = sheet
    a = observe(rigid(t, 1))
    g = torch.Generator().manual_seed(0)
    noisy = a.depth + 0.01 * torch.randn(a.depth.shape, generator=g) * a.mask  # per-pixel noise 5x the tolerance
    b = sft.Observation(rgb=a.rgb, depth=noisy, normals=a.normals, mask=a.mask, camera=a.camera)
    assert float((noisy - a.depth)[a.mask].abs().median()) > 0.002  # the per-pixel change alone would say "moved"
    assert _unchanged(a, b, 0.002)
    lifted = sft.Observation(rgb=a.rgb, depth=noisy - 0.006 * a.mask, normals=a.normals, mask=a.mask, camera=a.camera)
    assert not _unchanged(a, lifted, 0.002)  # a coherent change of 3x the tolerance is motion
    moved = observe(rigid(t, 2))
    assert not _unchanged(a, moved, 0.002)


def test_settling_goes_on_over_the_still_frames(sheet):
    """With a budget of renders per still frame the resting cloth's refinement runs over several
    frames, each keeping what it would return if stopped there, and ends where the one-frame
    settling ends."""
    t, _, observe = sheet
    truth = [rigid(t, k) for k in range(3)]
    frames = [observe(truth[1])] * 8 + [observe(truth[2])]
    # 25 iterations in phases of 5, its objective fixed from the 15th (the wide terms fade out)
    longer = QUICK.replace(first=QUICK.first.replace(refine=QUICK.first.refine.replace(iterations=25)))
    whole = list(track(frames, t, longer.replace(settle_evaluations=0), previous=[truth[0]]))
    steps = list(track(frames, t, longer.replace(settle_evaluations=1), previous=[truth[0]]))  # one phase a frame
    assert [r.info["settled"] for r in whole][:3] == [False, True, False]
    settling = [r.info["settling"] for r in steps]
    done = [r.info["settled"] for r in steps].index(True)
    assert done == 5 and settling[1:done] == [True] * 4 and not any(settling[done:])
    assert torch.equal(steps[done].vertices, whole[1].vertices)  # the same refinement, in pieces
    assert sum(r.info["evaluations"] for r in steps[1:done + 1]) == whole[1].info["evaluations"]
    phase = longer.first.refine.lbfgs_phase * longer.first.refine.lbfgs_evaluations
    assert all(0 < r.info["evaluations"] <= phase for r in steps[1:done + 1])
    # while its schedule changes a frame keeps the estimate the settling started from; then its best so far
    assert all(torch.equal(steps[k].vertices, steps[0].vertices) for k in (1, 2, 3))
    assert not torch.equal(steps[4].vertices, steps[0].vertices)
    assert torch.equal(steps[done + 1].vertices, steps[done].vertices) and steps[done + 1].info["evaluations"] == 0
    # motion before the end: the resting estimate so far stands and the frame is tracked from it
    cut = [observe(truth[1])] * 3 + [observe(truth[2])]
    ended = list(track(cut, t, longer.replace(settle_evaluations=1), previous=[truth[0]]))
    assert [r.info["settling"] for r in ended] == [False, True, True, False]
    assert ended[3].info["settling_ended"] and not ended[3].info["still"]
    assert float((ended[3].vertices - truth[2]).norm(dim=-1).mean()) < 0.04
    with pytest.raises(sft.InputError, match="settle_evaluations"):
        TrackSettings(settle_evaluations=-1)


def test_a_creeping_cloth_is_not_settled_again(sheet):
    """With ``resettle``, a frame that moves the estimate less than that from where the last
    settling left it does not start another settling at the next rest; a larger motion does."""
    t, _, observe = sheet
    truth = [rigid(t, k) for k in range(3)]
    crept = truth[1] + torch.tensor([0.0, 0.0, 0.01])  # a lift of 0.005 shorter sides: motion to the still test
    frames = [observe(truth[1]), observe(truth[1]), observe(crept), observe(crept), observe(truth[2]), observe(truth[2])]
    every = list(track(frames, t, QUICK.replace(resettle=0.0), previous=[truth[0]]))
    assert [r.info["settled"] for r in every] == [False, True, False, True, False, True]
    assert not any(r.info["rested"] for r in every)
    calm = list(track(frames, t, QUICK, previous=[truth[0]]))  # the default resettle, 0.02
    assert [r.info["settled"] for r in calm] == [False, True, False, False, False, True]
    assert [r.info["rested"] for r in calm] == [False, False, True, False, False, False]
    assert calm[3].info["still"] and calm[3].info["evaluations"] == 0
    assert torch.equal(calm[3].vertices, calm[2].vertices)
    assert float((calm[3].vertices - crept).norm(dim=-1).mean()) < 0.04
    for bad in (-0.1, 2.0):
        with pytest.raises(sft.InputError, match="resettle"):
            TrackSettings(resettle=bad)


def test_a_poorly_scored_frame_is_repaired_before_it_is_reinitialised(sheet, monkeypatch):
    """A tracked estimate that scores poorly (a corner pulled up, which one short refinement does
    not pull back) is refined by the single-frame method's refinement and kept when that scores
    well; the single-frame fit runs only without the repair."""
    import sft.pipeline.track as tracking

    t, _, observe = sheet
    truth = rigid(t, 1)
    pulled = truth.clone()
    pulled[0, 2] += 0.6  # a corner lifted by 0.3 shorter sides: its edges stretched far beyond the threshold
    weak = QUICK.replace(solver="render", refine=QUICK.refine.replace(iterations=1))
    worst = lambda v: float((v - truth).norm(dim=-1).max())  # noqa: E731

    def no_single_frame(*args):
        raise AssertionError("the single-frame fit ran although the repair scored well")

    monkeypatch.setattr(tracking, "_single_frame", no_single_frame)
    result = next(track([observe(truth)], t, weak, previous=[pulled]))
    assert result.info["tracked_quality"]["quality"] == "poor"
    assert any("edge stretch" in r for r in result.info["tracked_quality"]["reasons"])
    assert result.info["repaired"] and not result.info["reinitialised"]
    assert result.info["quality"]["quality"] == "good" and "repaired" in result.message
    assert worst(result.vertices) < 0.25 * worst(pulled), worst(result.vertices)  # the corner pulled back
    monkeypatch.undo()
    # without the repair the frame is fitted again by the single-frame method
    plain = next(track([observe(truth)], t, weak.replace(repair=False), previous=[pulled]))
    assert plain.info["reinitialised"] and not plain.info["repaired"]
    with pytest.raises(sft.InputError, match="repair"):
        TrackSettings(repair="yes")
    # the default solver's few Gauss-Newton steps pull the corner most of the way back themselves
    # (0.6 -> 0.2): its edges no longer fail the stretch threshold, and no repair runs
    direct = next(track([observe(truth)], t, QUICK, previous=[pulled]))
    assert direct.info["tracked_quality"]["quality"] == "good" and not direct.info["repaired"]
    assert worst(direct.vertices) < 0.4 * worst(pulled)
