"""From a camera's RGB-D frame to an :class:`~sft.Observation` the methods can fit.

Cleaning (:mod:`sft.rgbd.clean`), scene analysis (:mod:`sft.rgbd.scene`), the unit change from metres
to template units (the given or estimated scale), and a square crop around the cloth resized to the
working size (128 x 128 by default: what the shipped DeformNet was trained at, and what keeps the
differentiable refinement fast). The depth and colour outside the cloth are cleared, as in the
synthetic training data; normals come from the depth with kornia inside an eroded mask.

A depth-only frame (``frame.rgb`` None) gives a depth-only observation (``has_rgb`` False): the
steps that need colour are skipped and ``info`` says so (the registration check, the focal check
against the texture, and the colours of the segmentation: see :mod:`sft.rgbd.scene`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
import torch

from sft.camera import Camera
from sft.errors import InputError
from sft.observation import Observation, normals_from_depth
from sft.rgbd.align import align_depth_to_colour
from sft.rgbd.clean import clean_depth, fill_small_holes
from sft.rgbd.focal import estimate_focal_scale
from sft.rgbd.io import RGBD
from sft.rgbd.scene import Scene, analyse_scene, template_area
from sft.template import Template

__all__ = ["Prepared", "prepare_rgbd", "crop_square", "crop_window", "cropped_observation"]


@dataclass
class Prepared:
    """An observation ready to fit, and how it was made.

    Attributes:
        observation: in template units, world frame = the table frame found.
        metres_per_unit: multiply template-unit lengths by this to get metres.
        scene: the scene analysis (metres, the full image).
        info: what each step did, for result.json.
    """

    observation: Observation
    metres_per_unit: float
    scene: Scene
    info: dict = field(default_factory=dict)


def crop_square(mask: np.ndarray, margin: float = 0.15) -> tuple[int, int, int]:
    """(x0, y0, side) of a square around ``mask``'s bounding box, ``margin`` of its side added on
    each side. It may extend past the image (padded when cropping)."""
    ys, xs = np.nonzero(mask)
    x_lo, x_hi, y_lo, y_hi = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1
    side = int(math.ceil(max(x_hi - x_lo, y_hi - y_lo) * (1 + 2 * margin)))
    cx, cy = (x_lo + x_hi) / 2.0, (y_lo + y_hi) / 2.0
    return int(round(cx - side / 2.0)), int(round(cy - side / 2.0)), max(side, 2)


def _crop(image: np.ndarray, x0: int, y0: int, side: int, size: int, interpolation: int) -> np.ndarray:
    h, w = image.shape[:2]
    pad = max(0, -x0, -y0, x0 + side - w, y0 + side - h)
    if pad:
        image = cv2.copyMakeBorder(image, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=0)
    patch = image[y0 + pad:y0 + pad + side, x0 + pad:x0 + pad + side]
    return cv2.resize(patch, (size, size), interpolation=interpolation)


def _crop_depth_and_mask(depth: np.ndarray, mask: np.ndarray, x0: int, y0: int, side: int, size: int
                         ) -> tuple[np.ndarray, np.ndarray]:
    """The crop of a (H, W) depth (0 = invalid; zero outside the mask) and (H, W) bool mask, by
    area: a working pixel is cloth when at least half of its area in the frame is, and its depth
    is the mean of the valid depths under it when at least half of its area has one (else a hole).
    Pixel centres map as the colour's do (nearest-neighbour picking would shift the depth and mask
    by a quarter of a working pixel at a 2:1 reduction), and no depth is invented across the
    cloth's edge (only cloth depths are averaged)."""
    valid = (depth > 0).astype(np.float32)
    frac = _crop(mask.astype(np.float32), x0, y0, side, size, cv2.INTER_AREA)
    den = _crop(valid, x0, y0, side, size, cv2.INTER_AREA)
    num = _crop((depth * valid).astype(np.float32), x0, y0, side, size, cv2.INTER_AREA)
    out_mask = frac >= 0.5
    out_depth = np.where(out_mask & (den >= 0.5), num / np.maximum(den, 1e-6), 0.0).astype(np.float32)
    return out_depth, out_mask


def training_fov_deg() -> float:
    """Horizontal field of view of the simulated training cameras (:class:`sft.render.cameras.CameraSampling`)."""
    from sft.render.cameras import CameraSampling

    return CameraSampling().fov_deg


def crop_window(mask: np.ndarray, intrinsics: torch.Tensor, match_fov_deg: float | None = None) -> tuple[int, int, int]:
    """``(x0, y0, side)`` of the square crop :func:`prepare_rgbd` takes around ``mask`` (H, W) bool
    in an image of ``intrinsics`` (3, 3): the training cameras' field of view (``match_fov_deg``,
    default :func:`training_fov_deg`) centred on the principal point when the cloth lies inside it,
    else shifted to hold it, else the tight square of :func:`crop_square` when the cloth does not
    fit in that field of view."""
    x0, y0, side = crop_square(mask)
    k = intrinsics
    fov = training_fov_deg() if match_fov_deg is None else float(match_fov_deg)
    wide = int(round(2.0 * float(k[0, 0]) * math.tan(math.radians(fov) / 2.0)))
    if wide > side:  # the cloth fits in the training field of view: keep its apparent size
        # Centred on the principal point, as the training cameras are, when the cloth stays inside.
        px, py = int(round(float(k[0, 2]) + 0.5 - wide / 2.0)), int(round(float(k[1, 2]) + 0.5 - wide / 2.0))
        if px <= x0 and py <= y0 and px + wide >= x0 + side and py + wide >= y0 + side:
            x0, y0 = px, py
        else:
            x0, y0 = x0 - (wide - side) // 2, y0 - (wide - side) // 2
        side = wide
    return x0, y0, side


def cropped_observation(rgb: np.ndarray | None, depth: np.ndarray, mask: np.ndarray, intrinsics: torch.Tensor,
                        world_to_camera: np.ndarray, metres_per_unit: float, window: tuple[int, int, int] | None,
                        size: int | None) -> tuple[Observation, dict | None]:
    """The observation of a cleaned, segmented frame, in template units, cropped to ``window``
    (``(x0, y0, side)``, resized to ``size`` x ``size``; None: the full image), and the crop's
    record (None without one).

    Args:
        rgb: (H, W, 3) uint8 or None (depth only). depth: (H, W) metres, 0 = invalid.
        mask: (H, W) bool, the cloth. intrinsics: (3, 3) of the full image.
        world_to_camera: (4, 4) metres, the table frame.

    Raises:
        InputError: no cloth pixel left in the crop.
    """
    colour = rgb is not None
    mpu = float(metres_per_unit)
    rgb = np.where(mask[..., None], rgb, 0).astype(np.uint8) if colour else np.zeros((*mask.shape, 3), np.uint8)
    d = np.where(mask, depth, 0.0).astype(np.float32) / mpu
    k = intrinsics.double().clone()
    crop = None
    if window is not None:
        x0, y0, side = window
        f = size / side
        rgb = _crop(rgb, x0, y0, side, size, cv2.INTER_AREA)
        d, mask = _crop_depth_and_mask(d, mask, x0, y0, side, size)
        rgb = np.where(mask[..., None], rgb, 0).astype(np.uint8)  # area averaging bled colour over the edge
        # cv2.resize maps pixel centres: x' = (x - x0 + 0.5) f - 0.5.
        k[0, 0], k[1, 1] = k[0, 0] * f, k[1, 1] * f
        k[0, 2], k[1, 2] = (k[0, 2] - x0 + 0.5) * f - 0.5, (k[1, 2] - y0 + 0.5) * f - 0.5
        width = height = size
        crop = {"x0": x0, "y0": y0, "side": side, "size": size}
    else:
        height, width = d.shape
    w2c = torch.from_numpy(np.array(world_to_camera, dtype=np.float64))
    w2c[:3, 3] /= mpu
    camera = Camera(k.float(), w2c.float(), width=width, height=height)
    depth_t = torch.from_numpy(np.ascontiguousarray(d))[None]
    rgb_t = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).float() / 255.0
    mask_t = torch.from_numpy(mask)[None]
    if not mask_t.any():
        raise InputError("the cloth mask is empty after cropping")
    normals = normals_from_depth(depth_t[None], camera)[0]
    obs = Observation(rgb=rgb_t, depth=depth_t, normals=normals, mask=mask_t, camera=camera, has_rgb=colour)
    return obs, crop


def prepare_rgbd(
    frame: RGBD,
    template: Template,
    *,
    metres_per_unit: float | None = 1.0,
    fit_scale: bool = False,
    clean: bool = True,
    align: bool = True,
    calibrate_focal: bool = True,
    min_focal_change: float = 0.025,
    working_size: int | None = 128,
    match_fov_deg: float | None = None,
    seed: int = 0,
) -> Prepared:
    """Clean, segment, rescale and crop one frame.

    Args:
        metres_per_unit: the template's scale (1 for a metric template); ignored with ``fit_scale``.
        fit_scale: estimate the scale from the cloth's visible area (a lower bound when it folds
            over itself: hidden layers are not seen).
        align: check the depth-to-colour registration against the cloth and correct a small
            misregistration (:func:`sft.rgbd.align.align_depth_to_colour`).
        calibrate_focal: check the focal length against the template's texture
            (:func:`sft.rgbd.focal.estimate_focal_scale`; needs the scale known, not ``fit_scale``,
            and a textured cloth) and, when it is off by more than ``min_focal_change`` (relative;
            above the estimate's own scatter on frames whose focal length is right),
            prepare the frame again with the corrected focal length.
        working_size: side of the square crop around the cloth; ``None`` keeps the full image.
        match_fov_deg: size the crop so that it spans this field of view (the simulated training
            cameras' by default, :func:`training_fov_deg`), so that the cloth appears at the size and
            perspective DeformNet was trained on; a cloth that does not fit gets the tight crop.

    Raises:
        InputError: see :func:`sft.rgbd.scene.analyse_scene`.
    """
    if not fit_scale and not (metres_per_unit and metres_per_unit > 0):
        raise InputError(f"metres_per_unit must be positive (or fit_scale=True), got {metres_per_unit}")
    if working_size is not None and int(working_size) < 16:
        raise InputError(f"working_size must be at least 16 pixels, got {working_size}")
    depth = clean_depth(frame.depth) if clean else frame.depth
    registration = None
    colour = frame.rgb is not None
    if align and not colour:
        registration = {"skipped": "depth only: no colour image to check the registration against"}
    elif align:
        depth, registration = align_depth_to_colour(frame.rgb, depth, frame.camera, template, seed=seed)
        if registration["evidence"] and clean:
            depth = fill_small_holes(depth)  # pixels the re-registration left empty
    scene = analyse_scene(frame.rgb, depth, frame.camera, template, metres_per_unit=None if fit_scale else metres_per_unit, seed=seed)
    if fit_scale:
        metres_per_unit = math.sqrt(scene.visible_area / template_area(template))
    mpu = float(metres_per_unit)
    k = frame.camera.intrinsics[0].double().clone()
    info = {"metres_per_unit": mpu, "scale_fitted": bool(fit_scale), "cleaned": bool(clean), "registration": registration,
            "scene": scene.info, "colour": colour}
    window = None if working_size is None else crop_window(scene.mask, k, match_fov_deg)
    obs, crop = cropped_observation(frame.rgb, depth, scene.mask, k, scene.world_to_camera, mpu, window,
                                    None if working_size is None else int(working_size))
    if crop is not None:
        info["crop"] = crop
    # The focal length is checked against the texture's metric distances; that needs the scale
    # and the colour image (the texture matches).
    if calibrate_focal and not fit_scale and not colour:
        info["focal"] = {"scale": None, "applied": False, "skipped": "depth only: no texture matches to measure it with"}
    elif calibrate_focal and not fit_scale:
        focal = estimate_focal_scale(obs, template)
        focal["applied"] = focal["scale"] is not None and abs(focal["scale"] - 1.0) > min_focal_change
        info["focal"] = focal
        if focal["applied"]:
            k_fixed = frame.camera.intrinsics.clone()
            k_fixed[:, 0, 0] *= focal["scale"]
            k_fixed[:, 1, 1] *= focal["scale"]
            fixed = RGBD(rgb=frame.rgb, depth=frame.depth, depth_scale=frame.depth_scale,
                         camera=Camera(k_fixed[0], None, width=frame.camera.width, height=frame.camera.height))
            again = prepare_rgbd(fixed, template, metres_per_unit=mpu, clean=clean, align=align, calibrate_focal=False,
                                 working_size=working_size, match_fov_deg=match_fov_deg, seed=seed)
            again.info["focal"] = {**focal, "focal_px": [float(k_fixed[0, 0, 0]), float(k_fixed[0, 1, 1])]}
            return again
    return Prepared(observation=obs, metres_per_unit=mpu, scene=scene, info=info)
