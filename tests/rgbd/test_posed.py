"""Posed observations without a mask (sft.rgbd.posed, `sft fit OBS_DIR` without mask.png): the cloth
is segmented where a table plane is in view, the valid depth kept otherwise."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

import sft
from sft.camera import Camera
from sft.examples._make import rolled_towel
from sft.observation import Observation
from sft.rgbd.clean import remove_flying_pixels
from sft.rgbd.posed import cleaned, find_cloth_mask, is_camera_frame, masked_posed_observation, pose_table_plane, with_mask
from sft.rgbd.sensor import render_sensor_view

MPU = 0.1


@pytest.fixture(scope="module")
def template() -> sft.Template:
    return sft.Template.grid(4.0, 6.0, 11, 16)


def _posed(view, *, pose=True) -> Observation:
    """The sensor frame as a posed observation in template units, with no mask given."""
    h, w = view.depth.shape
    w2c = torch.from_numpy(view.world_to_camera.copy())
    w2c[:3, 3] /= MPU
    cam = Camera(torch.from_numpy(view.intrinsics).float(), w2c.float() if pose else None, width=w, height=h)
    depth = torch.from_numpy(view.depth.astype(np.float32) / view.depth_scale / MPU)[None]
    rgb = torch.from_numpy(view.rgb).permute(2, 0, 1).float() / 255.0
    return Observation.from_images(rgb, depth, cam)


@pytest.fixture(scope="module")
def scene(template):
    verts = rolled_towel(template)
    cam = Camera.look_at(eye=(0.8, -6.5, 8.0), target=(0.0, 0.3, 0.3), width=200, height=150, fov_deg=60.0)
    return render_sensor_view(template, verts, cam, metres_per_unit=MPU, distractor=True, seed=1)


def _iou(a, b) -> float:
    return float((a & b).sum() / (a | b).sum())


def test_pose_table_plane_is_the_worlds_z0():
    cam = Camera.look_at(eye=(1.0, -3.0, 4.0), target=(0.0, 0.0, 0.0), width=64, height=48, fov_deg=60.0)
    plane = pose_table_plane(cam.world_to_camera[0])
    world = torch.tensor([[0.3, -0.2, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 0.5]], dtype=torch.float64)
    w2c = cam.world_to_camera[0].double()
    pc = (world @ w2c[:3, :3].T + w2c[:3, 3]).numpy()
    heights = pc @ plane[:3] + plane[3]
    np.testing.assert_allclose(heights, [0.0, 0.0, 0.5], atol=1e-5)  # signed height above the table
    assert plane[3] > 0 and np.linalg.norm(plane[:3]) == pytest.approx(1.0)


@pytest.mark.parametrize("pose", [True, False], ids=["plane-from-pose", "plane-by-ransac"])
def test_cloth_found_beside_a_box(template, scene, pose):
    """A rolled towel on a table beside a box, no mask: IoU with the true mask at least 0.95."""
    obs = _posed(scene, pose=pose)
    found = find_cloth_mask(obs, template)
    assert found.mask is not None and found.warning is None
    assert ("pose" in found.source) == pose and ("RANSAC" in found.source) == (not pose)
    valid = obs.depth[0].numpy() > 0
    assert _iou(found.mask[0].numpy() & valid, scene.cloth_mask & valid) >= 0.95
    cut = with_mask(obs, found.mask, normals_from_depth=True)
    assert not cut.depth[~found.mask].any() and not cut.rgb[:, ~found.mask[0]].any()
    assert cut.mask.equal(found.mask)


def test_depth_cut_to_the_cloth_is_kept(template, scene):
    """Depth already cut to the cloth (no table in it) is the mask, without a warning."""
    obs = _posed(scene)
    only = torch.from_numpy(scene.cloth_mask)[None]
    cut = Observation.from_images(obs.rgb * only, obs.depth * only, obs.camera)
    found = find_cloth_mask(cut, template)
    assert found.mask is None and found.warning is None and "valid depth" in found.source
    same, again = masked_posed_observation(cut, template)
    assert same is cut and again.mask is None


def test_masked_posed_observation_cleans_a_camera_frame(template, scene):
    """A camera's frame is cleaned as the real-camera path cleans one, and the cloth found on the
    cleaned depth; ``clean=False`` segments the depth as given."""
    obs = _posed(scene)
    assert is_camera_frame(obs.depth[0].numpy())
    raw_depth = obs.depth[0].numpy()
    assert (remove_flying_pixels(raw_depth) != raw_depth).any()  # the sensor left flying pixels
    masked, found = masked_posed_observation(obs, template)
    assert found.mask is not None and masked.mask.equal(found.mask)
    assert found.info["cleaned"] and found.source.endswith("; depth cleaned")
    tidy = cleaned(obs)
    assert masked.depth.equal(with_mask(tidy, found.mask, normals_from_depth=True).depth)
    # the cleaned cloth lies nearer the true surface than the sensor's depth (exact render of the truth)
    from sft.render.raycast import render_template

    truth = torch.from_numpy(scene.cloth_verts / MPU).float()
    exact = render_template(template, obs.camera, truth).depth[0, 0].numpy()
    depth = masked.depth[0].numpy()
    both = found.mask[0].numpy() & (exact > 0) & (raw_depth > 0) & (depth > 0)
    assert np.abs(depth - exact)[both].mean() < 0.8 * np.abs(raw_depth - exact)[both].mean()
    valid = obs.depth[0].numpy() > 0
    assert _iou(found.mask[0].numpy() & valid, scene.cloth_mask & valid) >= 0.95
    as_given, plain = masked_posed_observation(obs, template, clean=False)
    assert not plain.info["cleaned"] and "cleaned" not in plain.source
    assert as_given.depth.equal(with_mask(obs, plain.mask, normals_from_depth=True).depth)


def test_cleaned_keeps_given_normals(template, scene):
    obs = _posed(scene)
    assert cleaned(obs, normals_from_depth=False).normals.equal(obs.normals)
    assert not cleaned(obs).normals.equal(obs.normals)  # recomputed from the cleaned depth


def test_full_depth_without_a_plane_warns(template):
    """Valid depth everywhere and no plane in it (a rough surface): a warning, and the depth kept."""
    cam = Camera.look_at(eye=(0.0, -0.5, 5.0), target=(0.0, 0.0, 0.0), width=64, height=48, fov_deg=60.0)
    rng = np.random.default_rng(0)
    depth = torch.from_numpy(rng.uniform(3.0, 7.0, (1, 48, 64)).astype(np.float32))
    found = find_cloth_mask(Observation.from_images(None, depth, cam), template)
    assert found.mask is None and "no table plane" in found.warning and "mask.png" in found.warning


def test_fit_folder_segments_and_says_so(template, scene, tmp_path):
    """`sft fit OBS_DIR` without mask.png: result.json names the segmentation; --mask-from-depth keeps
    every pixel of valid depth (and the table with it)."""
    from sft.pipeline.folder import fit_folder

    folder = tmp_path / "obs"
    _posed(scene).save(folder)
    (folder / "mask.png").unlink()
    template.save(tmp_path / "t.obj")
    fit_folder(folder, tmp_path / "a", template=tmp_path / "t.obj", method="template")
    a = json.loads((tmp_path / "a" / "result.json").read_text())
    assert a["inputs_used"]["mask"].startswith("segmented from colour and depth; table plane from the camera pose")
    assert a["segmentation"]["plane_from"] == "the camera pose's z = 0"
    from sft.schemas import validate

    validate(a, "result")
    fit_folder(folder, tmp_path / "b", template=tmp_path / "t.obj", method="template", mask_from_depth=True)
    b = json.loads((tmp_path / "b" / "result.json").read_text())
    assert b["inputs_used"]["mask"] == "from valid depth (--mask-from-depth)" and "segmentation" not in b


def test_a_table_without_a_cloth_is_refused(template):
    """A posed frame of a bare grey table: no cloth to find; the message names the ways out."""
    cam = Camera.look_at(eye=(0.0, -3.0, 6.0), target=(0.0, 0.0, 0.0), width=80, height=60, fov_deg=60.0)
    # the z-depth of the z = 0 plane along each pixel's ray
    rays = cam.depth_to_points(torch.ones(1, 1, 60, 80), frame="world")  # points at unit z-depth, world frame
    eye = torch.tensor([0.0, -3.0, 6.0])
    t = eye[2] / (eye[2] - rays[0, ..., 2])  # fraction of the way along eye -> point that reaches z = 0
    depth = t[None].float()
    grey = torch.full((3, 60, 80), 0.5)
    obs = Observation.from_images(grey, depth, cam)
    from sft.errors import InputError

    with pytest.raises(InputError, match="could not be found on the table plane.*give mask.png, or --mask-from-depth"):
        find_cloth_mask(obs, template)


def test_fit_folder_warns_when_nothing_tells_the_cloth_apart(template, tmp_path):
    """A posed folder whose valid depth covers the image and holds no plane: the fit runs, and the
    summary line and result.json carry the warning."""
    from sft.pipeline.folder import fit_folder

    cam = Camera.look_at(eye=(0.0, -0.5, 5.0), target=(0.0, 0.0, 0.0), width=64, height=48, fov_deg=60.0)
    rng = np.random.default_rng(1)
    depth = torch.from_numpy(rng.uniform(3.0, 7.0, (1, 48, 64)).astype(np.float32))
    obs = Observation.from_images(torch.full((3, 48, 64), 0.5), depth, cam)
    obs.save(tmp_path / "obs")
    (tmp_path / "obs" / "mask.png").unlink()
    summary = fit_folder(tmp_path / "obs", tmp_path / "fit", template=template, method="template")
    result = json.loads((tmp_path / "fit" / "result.json").read_text())
    assert "WARNING: no mask.png and no table plane" in summary
    assert result["warnings"] and "no table plane" in result["warnings"][0]
    assert result["inputs_used"]["mask"] == "from valid depth (no table plane in view)"
    from sft.schemas import validate

    validate(result, "result")
