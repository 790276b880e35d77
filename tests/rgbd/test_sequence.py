"""A camera's RGB-D sequence (sft.rgbd.sequence): the layouts, one camera kept for every frame,
the later frames' segmentation near the frame before, `sft track` on a camera's files, and the
sequence export through the simulated sensor."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest
import torch
from click.testing import CliRunner

import sft
from sft.camera import Camera
from sft.errors import InputError
from sft.rgbd.io import RGBD, read_rgbd
from sft.rgbd.prepare import prepare_rgbd
from sft.rgbd.scene import analyse_scene
from sft.rgbd.sensor import LABELS, render_sensor_view, save_sensor_view
from sft.rgbd.sequence import (
    PrepareSettings,
    RawSequence,
    SequenceCamera,
    prepare_like,
    raw_sequence_files,
    sequence_camera,
)

MPU = 0.1


@pytest.fixture(scope="module")
def template() -> sft.Template:
    return sft.Template.grid(4.0, 6.0, 11, 16)


def _camera(width=200, height=150):
    return Camera.look_at(eye=(0.8, -6.5, 8.0), target=(0.0, 0.3, 0.3), width=width, height=height, fov_deg=60.0)


def slide(template, k: int) -> torch.Tensor:
    """Frame ``k``: the flat cloth slid along x by 0.15 per frame, its far end lifted a little."""
    v = template.verts.clone()
    v[:, 0] += 0.15 * k
    v[:, 2] = 0.01 + 0.3 * torch.clamp(v[:, 1] - 1.5, min=0.0) ** 2 / 2.25
    return v


def _views(template, frames: int):
    """Sensor views of the sliding cloth: one camera, table and box for all, noise per frame."""
    scene = dict(table_size=(24.0, 24.0), table_centre=(0.0, 0.0), distractor_position=(-4.0, 2.0))
    return [render_sensor_view(template, slide(template, k), _camera(), metres_per_unit=MPU, seed=k, **scene)
            for k in range(frames)]


@pytest.fixture(scope="module")
def recording(template, tmp_path_factory):
    """A four-frame recording as numbered folders of a camera's files (with truth.json)."""
    root = tmp_path_factory.mktemp("rec") / "rec"
    for k, view in enumerate(_views(template, 4)):
        save_sensor_view(view, root / f"frame_{k:04d}")
    return root


def _frame(folder) -> RGBD:
    return read_rgbd(folder / "rgb.png", folder / "depth.png", folder / "intrinsics.json")


def _iou(a, b) -> float:
    return float((a & b).sum() / (a | b).sum())


def test_later_frames_share_the_first_frames_camera(template, recording):
    seq = RawSequence(raw_sequence_files(recording), template, PrepareSettings(metres_per_unit=MPU))
    obs = [f.load() for f in seq]
    assert seq.camera is not None and seq.info["frame_0000"]["first"]
    for o in obs[1:]:
        assert torch.equal(o.camera.intrinsics, obs[0].camera.intrinsics)
        assert torch.equal(o.camera.world_to_camera, obs[0].camera.world_to_camera)
        assert (o.height, o.width) == (128, 128)
    # each frame's mask is the cloth's: against the labels, at full resolution
    for k in range(1, 4):
        labels = cv2.imread(str(recording / f"frame_{k:04d}" / "labels.png"), cv2.IMREAD_UNCHANGED)
        prepared = prepare_like(_frame(recording / f"frame_{k:04d}"), template, seq.camera)
        assert _iou(prepared.scene.mask, labels == LABELS["cloth"]) > 0.97
    # one table frame for all: the truth moved into it is drawn where each frame shows the cloth
    from sft.render import render_template

    fixed = torch.tensor(seq.camera.world_to_camera, dtype=torch.float64)
    for k, o in enumerate(obs):
        truth = json.loads((recording / f"frame_{k:04d}" / "truth.json").read_text())
        w2c = torch.tensor(truth["world_to_camera"], dtype=torch.float64)
        cam_pts = torch.tensor(truth["cloth_verts"], dtype=torch.float64) @ w2c[:3, :3].T + w2c[:3, 3]
        verts = ((cam_pts - fixed[:3, 3]) @ fixed[:3, :3] / MPU).float()
        drawn = render_template(template, o.camera, verts).mask[0, 0]
        assert _iou(drawn.numpy(), o.mask[0].numpy()) > 0.95


def test_a_coarser_segmentation_finds_the_same_cloth(template, recording):
    """GrabCut on the image brought down to the working image's resolution (0.79 of this small
    camera's) against the camera's own: nearly the same mask, and the cloth's labels."""
    assert PrepareSettings().segmentation_resolution == 0.0  # off unless asked
    seq = RawSequence(raw_sequence_files(recording), template, PrepareSettings(metres_per_unit=MPU))
    seq.prepare(raw_sequence_files(recording)[0])
    x0, y0, side = seq.camera.window
    assert seq.camera.size / side < 0.8
    previous = None
    for k in range(1, 4):
        frame = _frame(recording / f"frame_{k:04d}")
        full = prepare_like(frame, template, seq.camera, previous=previous)
        coarse = prepare_like(frame, template, seq.camera, previous=previous, segmentation_resolution=1.0)
        labels = cv2.imread(str(recording / f"frame_{k:04d}" / "labels.png"), cv2.IMREAD_UNCHANGED)
        assert _iou(coarse.scene.mask, labels == LABELS["cloth"]) > 0.98
        assert _iou(coarse.scene.mask, full.scene.mask) > 0.98
        assert _iou(coarse.observation.mask[0].numpy(), full.observation.mask[0].numpy()) > 0.98
        previous = full.scene.mask
    with pytest.raises(sft.InputError, match="segmentation_resolution"):
        PrepareSettings(segmentation_resolution=-1.0)


def test_the_segmentation_near_the_previous_mask_matches_the_whole_image(template, recording):
    frame = _frame(recording / "frame_0002")
    whole = analyse_scene(frame.rgb, frame.depth, frame.camera, template, metres_per_unit=MPU)
    before = prepare_like(_frame(recording / "frame_0001"), template,
                          sequence_camera(prepare_rgbd(_frame(recording / "frame_0000"), template, metres_per_unit=MPU),
                                          _frame(recording / "frame_0000"))).scene.mask
    near = cv2.dilate(before.astype(np.uint8), np.ones((31, 31), np.uint8)) > 0
    local = analyse_scene(frame.rgb, frame.depth, frame.camera, template, metres_per_unit=MPU, plane=whole.plane,
                          grabcut_within=near)
    assert _iou(local.mask, whole.mask) > 0.98
    # nothing outside the region's bounding box (and the pixels above the table) is cloth
    far = np.zeros_like(near)
    far[:, :10] = True
    local = analyse_scene(frame.rgb, frame.depth, frame.camera, template, metres_per_unit=MPU, plane=whole.plane,
                          grabcut_within=far)
    assert local.mask.sum() <= whole.mask.sum()


def test_another_camera_is_refused(template, recording):
    first = _frame(recording / "frame_0000")
    camera = sequence_camera(prepare_rgbd(first, template, metres_per_unit=MPU), first)
    frame = _frame(recording / "frame_0001")
    k = frame.camera.intrinsics[0].clone()
    k[0, 0] *= 1.1
    other = RGBD(rgb=frame.rgb, depth=frame.depth, camera=Camera(k, None, width=frame.camera.width,
                                                                 height=frame.camera.height))
    with pytest.raises(InputError, match="intrinsics differ from the first frame's"):
        prepare_like(other, template, camera)
    small = RGBD(rgb=frame.rgb[:100], depth=frame.depth[:100],
                 camera=Camera(frame.camera.intrinsics[0], None, width=frame.camera.width, height=100))
    with pytest.raises(InputError, match="its images are 200 x 100, the first frame's 200 x 150"):
        prepare_like(small, template, camera)
    depth_only = RGBD(rgb=None, depth=frame.depth, camera=frame.camera)
    with pytest.raises(InputError, match="no colour image and the first frame has one"):
        prepare_like(depth_only, template, camera)


def test_sequence_camera_round_trip(template, recording):
    first = _frame(recording / "frame_0000")
    camera = sequence_camera(prepare_rgbd(first, template, metres_per_unit=MPU), first)
    again = SequenceCamera.from_dict(json.loads(json.dumps(camera.to_dict())))
    assert again == camera
    with pytest.raises(InputError, match="not a sequence camera record"):
        SequenceCamera.from_dict({"width": 3})
    with pytest.raises(InputError, match="not a sequence camera record"):
        SequenceCamera.from_dict({**camera.to_dict(), "plane": [0, 0, 1]})


def test_layouts(tmp_path, recording):
    assert [f.name for f in raw_sequence_files(recording)] == [f"frame_{k:04d}" for k in range(4)]
    # colour/ and depth/ folders of numbered images with the intrinsics beside them
    flat = tmp_path / "flat"
    (flat / "color").mkdir(parents=True)
    (flat / "depth").mkdir()
    for k in range(4):
        src = recording / f"frame_{k:04d}"
        shutil.copy(src / "rgb.png", flat / "color" / f"{k:06d}.png")
        shutil.copy(src / "depth.png", flat / "depth" / f"{k:06d}.png")
    shutil.copy(recording / "frame_0000" / "intrinsics.json", flat / "intrinsics.json")
    files = raw_sequence_files(flat)
    assert [f.name for f in files] == [f"{k:06d}" for k in range(4)]
    assert files[2].rgb == flat / "color" / "000002.png" and files[2].depth == flat / "depth" / "000002.png"
    # depth only
    only = tmp_path / "only"
    shutil.copytree(flat / "depth", only / "depth")
    shutil.copy(flat / "intrinsics.json", only / "intrinsics.json")
    assert all(f.rgb is None for f in raw_sequence_files(only))
    # bad layouts
    (flat / "color" / "000003.png").rename(flat / "color" / "000004.png")
    with pytest.raises(InputError, match="frame 4: colour image 000004.png has no depth image"):
        raw_sequence_files(flat)
    (only / "depth" / "000001.png").unlink()
    with pytest.raises(InputError, match="frame 1 is missing between 000000.png and 000002.png"):
        raw_sequence_files(only)
    (only / "intrinsics.json").unlink()
    with pytest.raises(InputError, match="no intrinsics.json"):
        raw_sequence_files(only)
    mixed = tmp_path / "mixed"
    shutil.copytree(recording / "frame_0000", mixed / "frame_0000")
    (mixed / "frame_0001").mkdir()
    with pytest.raises(InputError, match="frame_0001 holds no camera files"):
        raw_sequence_files(mixed)
    # observation folders are not a camera's files
    obs = tmp_path / "obs"
    sft.Observation.load(sft.example_path("towel")).save(obs / "frame_0000")
    assert raw_sequence_files(obs) is None


def test_track_a_cameras_files(template, recording, tmp_path):
    from sft_cli.main import cli

    template.save(tmp_path / "cloth.obj")
    out = tmp_path / "out"
    args = ["track", str(recording), "--template", str(tmp_path / "cloth.obj"), "--scale", str(MPU), "--out", str(out),
            "--set", "first.refine.iterations=10", "--set", "first.starts=network", "--no-overlay"]
    res = CliRunner().invoke(cli, args[:-1])
    assert res.exit_code == 0, res.output
    record = json.loads((out / "result.json").read_text())
    assert record["input"] == "camera files" and record["mesh_units"] == "metres"
    assert SequenceCamera.from_dict(record["sequence_camera"]).metres_per_unit == MPU
    assert sorted(p.name for p in (out / "observations").iterdir()) == [f"frame_{k:04d}" for k in range(4)]
    assert (out / "overlay.gif").stat().st_size > 0
    errors = [f["truth"]["mean_vertex_error_m"] for f in record["frames"]]
    assert max(errors) < 0.05 * 4 * MPU, errors  # within 5% of the shorter side (0.4 m), in the camera frame
    # the meshes are in metres in the table frame: the first one against the truth moved into that frame
    mesh = sft.Template.load(out / "meshes" / "frame_0003.obj").verts.double()
    data = np.load(out / "track.npz")
    assert np.allclose(mesh.numpy(), data["vertices"][3] * MPU, atol=1e-5) and float(data["metres_per_unit"]) == MPU
    # resume: a fifth frame goes on from the fourth with the camera kept in result.json
    view = _views(template, 5)[4]
    save_sensor_view(view, recording / "frame_0004")
    try:
        res = CliRunner().invoke(cli, args)
        assert res.exit_code == 0, res.output
        again = np.load(out / "track.npz")
        assert np.array_equal(again["seconds"][:4], data["seconds"]) and len(again["seconds"]) == 5
        record = json.loads((out / "result.json").read_text())
        assert record["frames"][4]["truth"]["mean_vertex_error_m"] < 0.05 * 4 * MPU
        # nothing new: the record keeps the sequence's camera
        assert CliRunner().invoke(cli, args).exit_code == 0
        assert json.loads((out / "result.json").read_text())["sequence_camera"] == record["sequence_camera"]
        # another preparation: refused
        res = CliRunner().invoke(cli, args + ["--no-clean"])
        assert res.exit_code == 2 and "holds a track of other frames" in res.output
        res = CliRunner().invoke(cli, args + ["--segmentation-resolution", "2"])
        assert res.exit_code == 2 and "holds a track of other frames" in res.output
        res = CliRunner().invoke(cli, args + ["--segmentation-resolution", "-1"])
        assert res.exit_code == 2 and "segmentation_resolution" in res.output
    finally:
        shutil.rmtree(recording / "frame_0004")


def test_prepare_settings():
    s = PrepareSettings(metres_per_unit=0.25)
    assert PrepareSettings.from_dict(s.to_dict()) == s
    with pytest.raises(InputError, match="working_size"):
        PrepareSettings(working_size=8)
    with pytest.raises(InputError, match="metres_per_unit"):
        PrepareSettings(metres_per_unit=0.0)
