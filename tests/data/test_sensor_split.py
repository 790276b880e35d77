"""`sft generate --sensor`: each sample also seen by the simulated depth camera and prepared as
`sft fit` prepares a camera's files; deterministic by seed, resumable, loadable as observations."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner

import sft
from sft.data import generate_split, load_split
from sft.data.sensor import SensorSampling
from sft.errors import InputError
from sft_cli.main import cli

SMALL = SensorSampling(resolutions=((120, 160),), distance_m=(0.9, 1.1))


@pytest.fixture(scope="module")
def sensor_split(tmp_path_factory):
    out = tmp_path_factory.mktemp("sensor-split")
    t = sft.Template.grid(2.0, 3.0, 9, 13)
    generate_split(out, split="train", count=3, template=t, image_size=(64, 64), workers=1, seed=5, progress=False,
                   sensor=SMALL)
    return out, t


def test_sensor_settings_round_trip_and_checks():
    assert SensorSampling.from_dict(json.loads(json.dumps(SMALL.to_dict()))) == SMALL
    with pytest.raises(InputError, match="at least 64 pixels"):
        SensorSampling(resolutions=((48, 64),))
    with pytest.raises(InputError, match="distance_m"):
        SensorSampling(distance_m=(1.0, 0.5))


def test_sensor_split_is_deterministic_resumable_and_keeps_the_exact_samples(sensor_split, tmp_path):
    out, t = sensor_split
    a = load_split(out / "train")
    assert a.has_sensor and a.meta["sensor"] == json.loads(json.dumps(SMALL.to_dict()))
    # the same seed, made in two runs (2 samples, then the third): the same bytes
    generate_split(tmp_path, split="train", count=3, template=t, image_size=(64, 64), workers=1, seed=5, progress=False,
                   sensor=SMALL, limit=2)
    generate_split(tmp_path, split="train", count=3, template=t, image_size=(64, 64), workers=1, seed=5, progress=False,
                   sensor=SMALL)
    b = load_split(tmp_path / "train")
    for name in ("sensor_rgb", "sensor_depth", "sensor_mask", "sensor_verts", "sensor_world_to_camera", "sensor_intrinsics",
                 "sensor_ok", "rgb", "verts"):
        np.testing.assert_array_equal(a.field(name), b.field(name))
    # the exact samples are those of a split made without --sensor
    plain = tmp_path / "plain"
    generate_split(plain, split="train", count=1, template=t, image_size=(64, 64), workers=1, seed=5, progress=False)
    c = load_split(plain / "train")
    np.testing.assert_array_equal(c.field("rgb")[0], a.field("rgb")[0])
    np.testing.assert_array_equal(c.field("verts")[0], a.field("verts")[0])
    with pytest.raises(InputError, match="without --sensor"):
        c.sensor_observation(0)


def test_sensor_observations_load_and_hold_the_truth(sensor_split, tmp_path):
    """The prepared observation is an observation folder's worth; the truth in its frame lands on
    its mask, and its edges keep the simulated lengths."""
    from sft.render.raycast import render_template

    out, t = sensor_split
    split = load_split(out / "train")
    ok = [i for i in range(3) if split.sensor_observation(i) is not None]
    assert ok, "the preparation found the cloth in no sample"
    i = ok[0]
    obs = split.sensor_observation(i)
    obs.save(tmp_path / "obs")
    again = sft.Observation.load(tmp_path / "obs")
    assert again.mask.equal(obs.mask) and (obs.width, obs.height) == (64, 64)
    truth = split.sensor_verts(i)
    drawn = render_template(t, obs.camera, truth).mask[0, 0]
    assert float((drawn & obs.mask[0]).sum() / (drawn | obs.mask[0]).sum()) > 0.8
    e = t.edges
    np.testing.assert_allclose((truth[e[:, 0]] - truth[e[:, 1]]).norm(dim=-1),
                               (split.verts(i)[e[:, 0]] - split.verts(i)[e[:, 1]]).norm(dim=-1), atol=2e-3)


def test_cli_refuses_small_sensor_images(tmp_path):
    res = CliRunner().invoke(cli, ["generate", "--out", str(tmp_path), "--count", "1", "--sensor", "--image-size", "48"])
    assert res.exit_code == 2 and "at least 64 x 64" in res.output
    assert not (tmp_path / "train").exists()


def test_sensor_split_view_and_training_on_a_mix(sensor_split, tmp_path):
    """sensor_split() reads every field from the sensor observation; `sft train --sensor-data`
    trains on those pairs beside the exact ones."""
    out, t = sensor_split
    split = load_split(out / "train")
    view = split.sensor_split()
    ok = [i for i in range(3) if split.sensor_observation(i) is not None]
    assert list(np.flatnonzero(view.field("done"))) == ok and view.name.endswith("[sensor]")
    i = ok[0]
    assert view.observation(i).depth.equal(split.sensor_observation(i).depth)
    assert view.verts(i).equal(split.sensor_verts(i))
    res = CliRunner().invoke(cli, ["train", "--data", str(out / "train"), "--sensor-data", str(out / "train"), "--out",
                                   str(tmp_path / "run"), "--epochs", "1", "--batch-size", "2", "--threads", "1"])
    assert res.exit_code == 0, res.output
    state = torch.load(tmp_path / "run" / "last.pt", map_location="cpu", weights_only=True)
    data = state["config"]["extra"]["data"]
    assert data == [str(out / "train"), str(out / "train") + " [sensor]"]
    assert state["config"]["extra"]["train_samples"] < 3 + len(ok)  # both views, less the held-out pairs
    res = CliRunner().invoke(cli, ["train", "--sensor-data", str(out / "missing"), "--out", str(tmp_path / "r2")])
    assert res.exit_code == 2


def test_sensor_camera_backs_off_until_the_cloth_is_in_view(tmp_path):
    """A draw closer than the cloth allows is moved back: the whole cloth projects inside the image."""
    from sft.data.sensor import sensor_sample

    t = sft.Template.grid(4.0, 6.0, 9, 13)
    cam = sft.Camera.look_at(eye=(0.0, -4.0, 9.0), target=(0.0, 0.0, 0.0), width=64, height=64, fov_deg=50.0)
    near = SensorSampling(resolutions=((120, 160),), distance_m=(0.3, 0.3), shorter_side_m=(0.4, 0.4), distractor=0.0,
                          focal_error=0.0, registration_deg=0.0)
    captured = {}
    import sft.rgbd.sensor as S

    real = S.render_sensor_view

    def spy(template, verts, camera, **kw):
        captured["camera"] = camera
        return real(template, verts, camera, **kw)

    S.render_sensor_view = spy
    try:
        sensor_sample(t, t.verts.numpy(), cam, np.random.default_rng(0), near, size=(64, 64), depth_scale=1000.0,
                      num_verts=t.num_verts, seed=0)
    finally:
        S.render_sensor_view = real
    uv = captured["camera"].project(t.verts[None].float())[0]
    assert (uv[:, 0] >= 0).all() and (uv[:, 0] <= 159).all() and (uv[:, 1] >= 0).all() and (uv[:, 1] <= 119).all()


def test_training_items_have_their_depth_holes_filled(sensor_split):
    """A training pair whose depth has holes inside its mask (a sensor view's) is given to the
    network filled, as prediction fills it; the depth measured elsewhere is unchanged."""
    from dataclasses import replace

    from sft.data.dataset import ClothDataset

    out, _ = sensor_split
    view = load_split(out / "train").sensor_split()
    i = int(np.flatnonzero(view.field("done"))[0])
    part = dict(view.parts[0])
    depth, mask = np.array(part["depth"]), np.asarray(part["mask"])
    ys, xs = np.nonzero(mask[i] & (depth[i] > 0))
    cy, cx = int(np.median(ys)), int(np.median(xs))
    hole = np.zeros(mask[i].shape, bool)
    hole[cy - 2:cy + 2, cx - 2:cx + 2] = True
    hole &= mask[i]
    depth[i][hole] = 0
    part["depth"] = depth
    holed = replace(view, parts=(part, *view.parts[1:]))
    before = ClothDataset(view)[i]
    item = ClothDataset(holed)[i]
    m = item["mask"][0]
    assert hole.sum() >= 8 and bool((item["depth"][0][m] > 0).all())
    keep = torch.from_numpy(~hole)
    assert torch.equal(item["depth"][0][keep], before["depth"][0][keep])
    import cv2

    inner = hole & cv2.erode(mask[i].astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)  # normals need neighbours
    assert inner.sum() >= 4 and bool((item["normals"][:, torch.from_numpy(inner)].norm(dim=0) > 0.5).all())
