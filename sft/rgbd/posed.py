"""The cloth's mask of a posed observation given without one.

An observation folder without ``mask.png`` used to take every pixel of valid depth as cloth. That
is right for a depth image already cut to the cloth, and wrong for a camera's frame with the table
(and whatever stands on it) in view: the table was fitted as cloth. :func:`find_cloth_mask` tells
the two apart. A depth image cut to the cloth leaves the image's edges empty; a camera's frame
reaches them (the table or the floor runs out of view). In a frame, when a plane holds enough of
the valid depth (the table: the camera pose's z = 0 when
the pose puts it there, else the dominant plane by RANSAC), the cloth is segmented as the
real-camera path does (:func:`sft.rgbd.scene.analyse_scene`: what stands above the plane, grown
over the parts lying flat by colour); otherwise the valid depth stays the mask, with a warning
when it covers the whole image (nothing then says where the cloth ends). A camera's frame is first
cleaned as the real-camera path cleans one (:func:`sft.rgbd.clean.clean_depth`: flying pixels out,
small holes filled, edge-preserving smoothing): its depth has a sensor's noise, not a renderer's.

Lengths are the observation's (template units); thresholds are relative to the median depth.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from sft.errors import InputError
from sft.observation import Observation
from sft.rgbd.io import camera_points
from sft.rgbd.scene import analyse_scene, fit_table_plane, grid_sample
from sft.template import Template

__all__ = ["PosedMask", "cleaned", "find_cloth_mask", "is_camera_frame", "masked_posed_observation", "pose_table_plane", "with_mask"]

# The share of the valid depth a plane must hold to be the table (as fit_table_plane's default).
MIN_TABLE_FRACTION = 0.15
# Valid depth over at least this share of the image "covers the whole image".
FULL_COVERAGE = 0.95
# A camera's frame: valid depth on at least this share of the image's border pixels.
FRAME_BORDER = 0.5


@dataclass
class PosedMask:
    """What :func:`find_cloth_mask` found.

    Attributes:
        mask: (1, H, W) bool, the cloth; None: keep the valid depth as the mask.
        source: how the mask was made, for ``result.json``'s ``inputs_used.mask``.
        warning: a message for the user (no table found and the depth covers the whole image), or None.
        info: the plane, its inlier share and the scene analysis's counts.
    """

    mask: torch.Tensor | None
    source: str
    warning: str | None = None
    info: dict = field(default_factory=dict)


def pose_table_plane(world_to_camera: torch.Tensor | np.ndarray) -> np.ndarray:
    """(4,) float64 the world's z = 0 plane in the camera frame, ``n . p + d = 0`` with unit ``n``
    towards the camera (``d > 0`` when the camera is above it).

    Args:
        world_to_camera: (4, 4) rigid transform.
    """
    w2c = np.asarray(world_to_camera, dtype=np.float64)
    n = w2c[:3, :3][:, 2].copy()  # the world's z axis in the camera frame
    d = -float(n @ w2c[:3, 3])
    if d < 0:
        n, d = -n, -d
    return np.array([*n, d])


def is_camera_frame(depth: np.ndarray) -> bool:
    """Whether an (H, W) depth image (0 = invalid) is a camera's frame: at least 100 pixels of
    valid depth, reaching at least half of the image's border pixels (a depth image cut to the
    cloth leaves the edges empty; a camera's view of a table runs out of the image)."""
    valid = depth > 0
    return bool(valid.sum() >= 100 and _border_fraction(valid) >= FRAME_BORDER)


def _border_fraction(valid: np.ndarray) -> float:
    """The share of an (H, W) bool image's border pixels that are True."""
    return float(np.concatenate([valid[0], valid[-1], valid[:, 0], valid[:, -1]]).mean())


def find_cloth_mask(obs: Observation, template: Template, *, plane_distance: float = 0.01, seed: int = 0) -> PosedMask:
    """The cloth's mask in ``obs`` (one view, no ``mask.png``), found from its depth and colour.

    Args:
        obs: the observation; its mask is ignored (it is the valid depth when none was given).
        template: the cloth (its texture tells it from other objects, its area bounds its size).
        plane_distance: the table's inlier distance, a fraction of the median depth.
        seed: RANSAC and GrabCut seeds.

    Returns:
        :class:`PosedMask`: ``mask`` None (keep the valid depth) when the depth is cut to the cloth
        (valid on fewer than half of the image's border pixels) or no plane holds at least 15% of
        it (``warning`` then says so when it covers the image).

    Raises:
        InputError: a table was found but no single cloth on it (see
            :func:`sft.rgbd.scene.analyse_scene`); the message suggests ``mask.png`` or
            ``--mask-from-depth``.
    """
    depth = obs.depth[0].detach().cpu().double().numpy()
    valid = depth > 0
    camera = obs.camera
    coverage = float(valid.mean())
    info: dict = {"valid_depth_fraction": coverage}
    info["border_valid_fraction"] = _border_fraction(valid)
    if not is_camera_frame(depth):
        return PosedMask(None, "from valid depth (cut to the cloth: it does not reach the image's edges)", None,
                         {**info, "plane": None})
    pts = camera_points(depth, camera)
    z_med = float(np.median(depth[valid]))
    tol = plane_distance * z_med
    plane, where = None, None
    if camera.world_to_camera is not None:
        candidate = pose_table_plane(camera.world_to_camera[0].detach().cpu())
        share = float((np.abs(pts[valid] @ candidate[:3] + candidate[3]) <= tol).mean())
        info["pose_plane_fraction"] = share
        if share >= MIN_TABLE_FRACTION:
            plane, where = candidate, "the camera pose's z = 0"
    if plane is None:
        try:
            plane, _ = fit_table_plane(pts[valid & grid_sample(valid)], distance=tol, seed=seed,
                                       min_fraction=MIN_TABLE_FRACTION)
            where = "RANSAC"
        except InputError:
            plane = None
    if plane is None:
        warning = None
        if coverage >= FULL_COVERAGE:
            warning = (f"no mask.png and no table plane in the depth (none holds {100 * MIN_TABLE_FRACTION:.0f}% of "
                       f"it), and valid depth covers {100 * coverage:.0f}% of the image: the whole depth image was "
                       "taken as cloth; give mask.png")
        return PosedMask(None, "from valid depth (no table plane in view)", warning, {**info, "plane": None})
    rgb = None
    if obs.has_rgb:
        rgb = (obs.rgb.detach().cpu().permute(1, 2, 0).numpy() * 255.0 + 0.5).clip(0, 255).astype(np.uint8)
    try:
        scene = analyse_scene(rgb, depth, camera, template, metres_per_unit=1.0, plane_distance=plane_distance,
                              seed=seed, plane=plane)
    except InputError as exc:
        raise InputError(f"no mask.png, and the cloth could not be found on the table plane ({where}): {exc}; "
                         "give mask.png, or --mask-from-depth to take all valid depth as cloth") from None
    how = "colour and depth" if obs.has_rgb else "depth (above the table plane)"
    info.update(plane=plane.tolist(), plane_from=where, scene={k: v for k, v in scene.info.items() if k != "plane"})
    return PosedMask(torch.from_numpy(scene.mask)[None], f"segmented from {how}; table plane from {where}", None, info)


def with_mask(obs: Observation, mask: torch.Tensor, *, normals_from_depth: bool = False) -> Observation:
    """``obs`` with ``mask`` (1, H, W) bool, its colour, depth and normals cleared outside it (as in
    the synthetic data and the real-camera path's observations); ``normals_from_depth``: recompute
    the normals from the cleared depth (when they came from the depth, so that none mixes the
    cloth's edge with the table behind it)."""
    m = mask.to(obs.depth.device)
    keep = m.to(obs.depth.dtype)
    rgb = obs.rgb * keep if obs.has_rgb else None
    normals = None if normals_from_depth else obs.normals * keep
    return Observation.from_images(rgb, obs.depth * keep, obs.camera, normals=normals, mask=m,
                                   depth_scale=obs.depth_scale)


def cleaned(obs: Observation, *, normals_from_depth: bool = True) -> Observation:
    """``obs`` with its depth cleaned (:func:`sft.rgbd.clean.clean_depth`) and, when they came from
    the depth, its normals recomputed from the cleaned depth."""
    from sft.rgbd.clean import clean_depth

    depth = clean_depth(obs.depth[0].detach().cpu().numpy())
    depth_t = torch.from_numpy(depth).to(obs.depth)[None]
    return Observation.from_images(obs.rgb if obs.has_rgb else None, depth_t, obs.camera,
                                   normals=None if normals_from_depth else obs.normals, depth_scale=obs.depth_scale)


def masked_posed_observation(obs: Observation, template: Template, *, normals_from_depth: bool = True,
                             clean: bool = True, seed: int = 0) -> tuple[Observation, PosedMask]:
    """``obs`` (a posed view given without a mask) with the cloth's mask :func:`find_cloth_mask`
    found applied (:func:`with_mask`), or as it was when it keeps the valid depth; and what was found.

    Args:
        normals_from_depth: the normals came from the depth (no ``normals.png``): recompute them
            from the cleared depth.
        clean: a camera's frame (:func:`is_camera_frame`) is cleaned (:func:`cleaned`), as the
            real-camera path cleans one, and the cloth found on the cleaned frame; when no table
            is found there, the frame is kept as given. ``info['cleaned']`` says which.
    """
    if clean and is_camera_frame(obs.depth[0].detach().cpu().numpy()):
        tidy = cleaned(obs, normals_from_depth=normals_from_depth)
        found = find_cloth_mask(tidy, template, seed=seed)
        if found.mask is not None:
            found.info["cleaned"] = True
            found.source += "; depth cleaned"
            return with_mask(tidy, found.mask, normals_from_depth=normals_from_depth), found
    # no table to segment the cloth on: the valid depth as given is the mask
    found = find_cloth_mask(obs, template, seed=seed)
    found.info["cleaned"] = False
    if found.mask is None:
        return obs, found
    return with_mask(obs, found.mask, normals_from_depth=normals_from_depth), found
