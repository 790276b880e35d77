"""Splits of sequences (`sft generate --sequence`): deterministic, resumable, the frames exposed,
the recorder leaves the physics alone; and the sequence benchmark's measures."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from sft.data import ClothDataset, generate_split, load_split
from sft.data.storage import SEQUENCE_FIELDS
from sft.errors import InputError
from sft_cli.main import cli

TINY = dict(count=2, image_size=(32, 32), progress=False, workers=1, seed=3)


@pytest.fixture(scope="module")
def sequences(tmp_path_factory, tiny_template):
    out = tmp_path_factory.mktemp("seq")
    generate_split(out, split="test", template=tiny_template, sequence=(6, 10.0), **TINY)
    return out


def _fields(folder):
    split = load_split(folder)
    return {name: np.asarray(split.field(name)) for name in SEQUENCE_FIELDS + ("verts",)}


def test_recording_leaves_the_physics_alone(tiny_template):
    from sft.sim import ClothScene, simulate_sample

    scene = ClothScene(tiny_template)
    plain = simulate_sample(tiny_template, np.random.default_rng(5), scene=scene)
    recorded = simulate_sample(tiny_template, np.random.default_rng(5), scene=scene, frames=(30, 10.0))
    assert np.array_equal(plain.verts, recorded.verts) and plain.frames is None
    assert recorded.frames.shape == (30, tiny_template.num_verts, 3)
    assert np.allclose(recorded.frame_times, np.arange(30) / 10.0)
    assert recorded.frame_held[0] and not recorded.frame_held[-1]  # grasped at the start, released at the end
    assert np.array_equal(recorded.frames[-1], recorded.verts)  # 3 s: the cloth has settled and lies still
    assert scene.on_step is None
    with pytest.raises(ValueError, match="frame count"):
        simulate_sample(tiny_template, np.random.default_rng(5), scene=scene, frames=(0, 10.0))


def test_layout_and_access(sequences, tiny_template):
    split = load_split(sequences / "test")
    assert split.is_sequence and split.num_frames == 6 and len(split) == 2
    assert split.meta["sequence"] == {"frames": 6, "fps": 10.0}
    s = split[1]
    assert s["seq_rgb"].shape == (6, 32, 32, 3) and s["seq_verts"].shape == (6, tiny_template.num_verts, 3)
    truth = split.sequence_verts(1)
    assert truth.shape == (6, tiny_template.num_verts, 3) and torch.equal(split.frame_verts(1, 4), truth[4])
    # each frame's observation is the exact render of its vertices with the sample's one camera
    from sft.render import render_template

    obs = split.frame_observation(1, 4)
    r = render_template(tiny_template, split.camera(1), truth[4])
    assert (r.mask[0, 0] == obs.mask[0]).float().mean() > 0.99
    assert len(split.sequence(1)) == 6
    frames = split.frame_split()
    assert len(frames) == 12 and frames.name.endswith("[frames]") and frames.frame_split() is frames
    item = ClothDataset(frames)[1 * 6 + 4]
    assert torch.equal(item["verts"], truth[4]) and torch.equal(item["mask"], obs.mask)
    assert np.allclose(np.asarray(frames.field("frame_time"))[:6], np.arange(6) / 10.0)
    with pytest.raises(IndexError):
        split.frame_observation(0, 6)


def test_deterministic_and_resumable(sequences, tmp_path, tiny_template):
    again = tmp_path / "again"
    generate_split(again, split="test", template=tiny_template, sequence=(6, 10.0), limit=1, **TINY)
    assert load_split(again / "test", allow_incomplete=True).field("done").tolist() == [1, 0]
    generate_split(again, split="test", template=tiny_template, sequence=(6, 10.0), **TINY)
    a, b = _fields(sequences / "test"), _fields(again / "test")
    for name in a:
        assert a[name].tobytes() == b[name].tobytes(), name
    with pytest.raises(InputError, match="other settings"):
        generate_split(again, split="test", template=tiny_template, sequence=(8, 10.0), **TINY)


def test_export_sequence(sequences, tmp_path, tiny_template):
    from sft.rgbd.sequence import raw_sequence_files
    from sft.pipeline.track import sequence_folders

    out = tmp_path / "exact"
    res = CliRunner().invoke(cli, ["export-sample", str(sequences / "test"), "1", str(out), "--sequence"])
    assert res.exit_code == 0, res.output
    split = load_split(sequences / "test")
    folders = sequence_folders(out)
    assert [f.name for f in folders] == [f"frame_{k:04d}" for k in range(6)]
    from sft import Observation, Template

    obs = Observation.load(folders[3])
    assert torch.equal(obs.mask, split.frame_observation(1, 3).mask)
    assert torch.allclose(Template.load(folders[3] / "gt_mesh.obj").verts, split.frame_verts(1, 3), atol=1e-5)
    res = CliRunner().invoke(cli, ["export-sample", str(sequences / "test"), "1", str(out), "--sequence"])
    assert res.exit_code == 2 and "already holds frames" in res.output
    # through the sensor: a camera's files, one camera, table and box for all frames, noise per frame
    cam = tmp_path / "cam"
    args = ["export-sample", str(sequences / "test"), "1", str(cam), "--sequence", "--sensor", "--width", "96",
            "--height", "72"]
    with pytest.warns(UserWarning, match="distractor"):  # a small image: the box barely fits in view
        res = CliRunner().invoke(cli, args)
    assert res.exit_code == 0, res.output
    files = raw_sequence_files(cam)
    assert len(files) == 6 and all(f.rgb is not None for f in files)
    truth = [json.loads((cam / f.name / "truth.json").read_text()) for f in files]
    assert all(t["world_to_camera"] == truth[0]["world_to_camera"] for t in truth)
    assert np.allclose(np.asarray(truth[5]["cloth_verts"]), split.frame_verts(1, 5).double().numpy() * 0.1)
    import cv2

    labels = [cv2.imread(str(cam / f.name / "labels.png"), cv2.IMREAD_UNCHANGED) for f in files]
    assert (labels[0] == 2).any() and (labels[0] == 3).any()  # the table and the box
    box = [lab == 3 for lab in labels]
    assert all(np.array_equal(b, box[0]) or (b ^ box[0]).mean() < 0.02 for b in box)  # the box stays
    depth = [cv2.imread(str(cam / f.name / "depth.png"), cv2.IMREAD_UNCHANGED) for f in files]
    assert not np.array_equal(depth[4], depth[5])  # the sensor's noise is drawn anew for every frame
    again = tmp_path / "again"
    with pytest.warns(UserWarning, match="distractor"):
        assert CliRunner().invoke(cli, args[:3] + [str(again)] + args[4:]).exit_code == 0
    for f in files:
        for name in ("rgb.png", "depth.png"):
            assert (cam / f.name / name).read_bytes() == (again / f.name / name).read_bytes()
    res = CliRunner().invoke(cli, ["export-sample", str(sequences / "test"), "1", str(tmp_path / "x"), "--sensor"])
    assert res.exit_code == 2 and "--sensor goes with --sequence" in res.output


def test_export_sequence_of_a_single_frame_split(tmp_path, tiny_template):
    from sft.data import export_sequence

    generate_split(tmp_path, split="test", template=tiny_template, **{**TINY, "count": 1})
    with pytest.raises(InputError, match="not a split of sequences"):
        export_sequence(tmp_path / "test", 0, tmp_path / "out")


@pytest.mark.parametrize("sequence, match", [((1, 10.0), "2 to 1000 frames"), ((5, 0.0), "frame rate")])
def test_bad_sequence_settings(tmp_path, tiny_template, sequence, match):
    with pytest.raises(InputError, match=match):
        generate_split(tmp_path, split="test", template=tiny_template, sequence=sequence, **TINY)


def test_single_frame_split_has_no_frames(tmp_path, tiny_template):
    generate_split(tmp_path, split="test", template=tiny_template, **{**TINY, "count": 1})
    split = load_split(tmp_path / "test")
    assert not split.is_sequence and split.num_frames == 0
    with pytest.raises(InputError, match="made without --sequence"):
        split.sequence(0)
    res = CliRunner().invoke(cli, ["bench", "--data", str(tmp_path), "--methods", "track", "--out", str(tmp_path / "b")])
    assert res.exit_code == 2 and "runs on sequences" in res.output


def test_jitter_against_its_formula():
    from sft.eval.track import jitter

    v = torch.zeros(4, 2, 3)
    v[:, 0, 0] = torch.tensor([0.0, 1.0, 3.0, 3.0])  # accelerations 1 and -2 on vertex 0, none on vertex 1
    assert jitter(v) == pytest.approx((1.0 + 2.0 + 0.0 + 0.0) / 4)
    assert jitter(v[:2]) == 0.0


def test_error_spread_against_its_definition():
    from sft.eval.track import error_spread

    errors = [float(k) for k in range(1, 21)]  # the 95th percentile by linear interpolation: 19.05; median 10.5
    assert error_spread(errors) == pytest.approx(19.05 / 10.5)
    assert error_spread([0.0, 0.0, 1.0]) == pytest.approx(0.9 / 1e-12)  # a zero median is floored


def test_summary_of_records():
    from sft.eval.track import summarize_sequences

    def frame(k, err, secs, reinit=False, still=False, damping=None, settled=False, repaired=False):
        return {"frame": k, "error": err, "symmetric_error": err, "seconds": secs, "reinitialised": reinit,
                "evaluations": 3, "still": still, "damping": damping, "settled": settled, "repaired": repaired}

    records = [{"sequence": 0, "frames": [frame(0, 0.1, 5.0, True), frame(1, 0.2, 0.1, damping=0.7, repaired=True),
                                          frame(2, 0.3, 0.2, still=True, settled=True)],
                "single": {"hybrid": [{"frame": 1, "error": 0.4, "symmetric_error": 0.4, "seconds": 2.0}]},
                "jitter": 0.2, "jitter_truth": 0.1, "p95_over_median": 1.4}]
    s = summarize_sequences(records, ["hybrid"])
    assert s["track"]["error"]["mean"] == pytest.approx(0.2) and s["track"]["reinitialised_share"] == 0.0
    assert s["track"]["ms_per_frame"]["median"] == pytest.approx(150.0)
    assert s["track"]["ms_per_refined_frame"]["median"] == pytest.approx(100.0)
    assert s["track"]["still_share"] == pytest.approx(1 / 3) and s["track"]["jitter_ratio"]["mean"] == pytest.approx(2.0)
    assert s["single"]["hybrid"]["track_error_same_frames"] == pytest.approx(0.2)
    assert s["single"]["hybrid"]["track_over_single"] == pytest.approx(0.5)
    assert s["track"]["error_by_frame"] == pytest.approx([0.1, 0.2, 0.3])
    assert s["track"]["damping_share"] == {"0.7": 1.0}  # of the refined frames with a velocity
    assert s["track"]["settling_share"] == pytest.approx(1 / 3)
    assert s["track"]["ms_per_settling_frame"]["median"] == pytest.approx(200.0)
    assert s["track"]["repaired_share"] == pytest.approx(1 / 3)


@pytest.mark.slow
def test_bench_on_sequences(sequences, tmp_path):
    out = tmp_path / "b"
    args = ["bench", "--data", str(sequences), "--methods", "track,hybrid", "--every", "3", "--out", str(out),
            "--set", "track:first.refine.iterations=5", "--set", "hybrid:refine.iterations=5"]
    res = CliRunner().invoke(cli, args)
    assert res.exit_code == 0, res.output
    summary = json.loads((out / "results.json").read_text())
    assert summary["sequences"] == 2 and summary["frames"] == 12
    assert summary["single"]["hybrid"]["frames"] == 4  # frames 2 and 5 of each sequence
    assert summary["track_settings"]["first"]["refine"]["iterations"] == 5
    assert (out / "error_by_frame.png").stat().st_size > 0 and "Tracking benchmark" in (out / "report.md").read_text()
    lines = (out / "sequences.jsonl").read_text().splitlines()
    res = CliRunner().invoke(cli, args)  # resumes: nothing to do
    assert res.exit_code == 0 and (out / "sequences.jsonl").read_text().splitlines() == lines
    res = CliRunner().invoke(cli, args[:-2] + ["--set", "hybrid:refine.iterations=6"])
    assert res.exit_code == 2 and "other settings" in res.output
