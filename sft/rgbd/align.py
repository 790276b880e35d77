"""Checking and correcting the registration of depth to colour from the cloth itself.

A depth-to-colour calibration that is off by a degree or two (a RealSense re-seated in its mount,
a Kinect's factory values for another unit) moves the depth by several pixels against the colour,
and every method then fits the cloth where the depth says while the truth is where the colour says.
The cloth shows the offset: it stands off the table by its thickness (a few millimetres) and, where
it folds, by more, and those depth pixels must land on pixels with the template's colours. This
module searches the image shift that lays the depth's heights onto the cloth's colours best, and
re-registers the depth by the small rotation about the camera centre that makes that shift. When
the evidence for a shift is weak (see :func:`estimate_depth_shift`) nothing is changed.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from sft.camera import Camera
from sft.rgbd.io import camera_points, rotate_depth
from sft.rgbd.scene import colour_likelihood, fit_table_plane, grid_sample
from sft.template import Template

__all__ = ["estimate_depth_shift", "shift_rotation", "align_depth_to_colour"]


def _heights(depth: np.ndarray, camera: Camera, plane_distance: float, seed: int) -> tuple[np.ndarray, float]:
    """(H, W) height of each valid depth pixel above the table plane (0 where invalid), and the
    median depth. The RANSAC plane is refitted by least squares to its inliers: the cloth's few
    millimetres of thickness are the signal here."""
    valid = depth > 0
    z_med = float(np.median(depth[valid]))
    pts = camera_points(depth, camera)
    q = pts[valid & grid_sample(valid)]
    _, inliers = fit_table_plane(q, distance=plane_distance * z_med, seed=seed)
    q = q[inliers]
    centre = q.mean(0)
    normal = np.linalg.svd(q - centre, full_matrices=False)[2][2]
    if normal @ centre > 0:  # towards the camera
        normal = -normal
    return np.where(valid, (pts - centre) @ normal, 0.0), z_med


def _subpixel(scores: np.ndarray, r: int, c: int) -> tuple[float, float]:
    """Parabola through the peak and its neighbours, along each axis."""
    def vertex(a, b, e):
        den = a - 2.0 * b + e
        return 0.0 if den >= 0 else float(np.clip(0.5 * (a - e) / den, -0.5, 0.5))

    h, w = scores.shape
    dc = vertex(scores[r, c - 1], scores[r, c], scores[r, c + 1]) if 0 < c < w - 1 else 0.0
    dr = vertex(scores[r - 1, c], scores[r, c], scores[r + 1, c]) if 0 < r < h - 1 else 0.0
    return c + dc, r + dr


def estimate_depth_shift(
    rgb: np.ndarray,
    depth: np.ndarray,
    camera: Camera,
    template: Template,
    *,
    max_shift: float = 0.06,
    min_gain: float = 0.05,
    max_height: float = 0.02,
    min_overlap: float = 0.25,
    min_contrast: float = 5.0,
    min_thickness: float = 0.001,
    plane_distance: float = 0.01,
    seed: int = 0,
) -> dict:
    """The image shift (pixels) that moves the depth onto the colour.

    Each pixel's height above the table plane (signed, clipped to ``max_height`` x the median depth
    so that a tall fold does not outweigh the rest) weighs the colour log-likelihood ratio of cloth
    (the template's hue-saturation histogram against the image's,
    :func:`sft.rgbd.scene.colour_likelihood`) at the pixel shifted by ``d``; every shift up to
    ``max_shift`` x the image width is scored at once by cross-correlation (OpenCV
    ``matchTemplate``), the peak refined to a fraction of a pixel. Both the cloth's thickness (a few
    millimetres, above the depth noise once summed over the cloth) and its folds carry the signal.
    Raised pieces (more than ``plane_distance`` x the median depth up) that no shift lays onto cloth
    colours, or of which less than ``min_overlap`` shows cloth colours as registered, are left out:
    a box or a hand beside the cloth would otherwise be dragged onto it. There must be a signal: the
    heights of cloth-coloured pixels above those of the other pixels near them by ``min_contrast``
    standard errors (Welch's t) and by ``min_thickness`` metres on average (a real cloth is at least
    that thick; a synthetic mesh lying exactly on the table shows nothing); and the
    best shift must beat no shift by ``min_gain`` (nats per unit of weight) and lie inside the
    search window. Else the shift is (0, 0).

    Args:
        rgb: (H, W, 3) uint8. depth: (H, W) metres, 0 = invalid, already in the colour image.

    Returns:
        ``{"shift_px": [dx, dy], "at_px": [u, v] (where the evidence is centred) or None, "score": s,
        "score_at_zero": s0, "evidence": bool}``, with ``height_contrast`` and
        ``height_difference_m`` once they are computed.
    """
    if not isinstance(depth, np.ndarray) or depth.ndim != 2:
        raise ValueError(f"depth must be an (H, W) array, got {getattr(depth, 'shape', type(depth).__name__)}")
    if not isinstance(rgb, np.ndarray) or rgb.dtype != np.uint8 or rgb.shape != (*depth.shape, 3):
        raise ValueError(f"rgb must be a uint8 array of shape {(*depth.shape, 3)} (the depth's size), got "
                         f"{getattr(rgb, 'dtype', type(rgb).__name__)} {getattr(rgb, 'shape', '')}")
    out = {"shift_px": [0.0, 0.0], "at_px": None, "score": None, "score_at_zero": None, "evidence": False}
    w = depth.shape[1]
    if (depth > 0).sum() < 100:  # nothing to go on; the scene analysis says why
        return out
    heights, z_med = _heights(depth, camera, plane_distance, seed)
    s = max(1, int(round(max_shift * w)))
    like = colour_likelihood(rgb, template)
    padded = cv2.copyMakeBorder(like, s, s, s, s, cv2.BORDER_CONSTANT, value=0.0)
    # Signed heights (the table's noise averages out), only where some shift can reach cloth colours
    # (elsewhere a pixel adds noise, no signal). Not weighed by the depth noise's inverse variance:
    # that weight varies across the image as depth does, and its gradient biased the peak.
    near_cloth = cv2.dilate((like > 0).astype(np.uint8), np.ones((2 * s + 1, 2 * s + 1), np.uint8)) > 0
    weight = (np.clip(heights, -max_height * z_med, max_height * z_med) * near_cloth).astype(np.float32)
    cloth_level = float(like[like > 0].mean()) if (like > 0).any() else 0.0
    raised = heights > plane_distance * z_med
    count, labels, stats, _ = cv2.connectedComponentsWithStats(raised.astype(np.uint8), connectivity=8)
    for i in range(1, count):
        x, y, bw, bh, area = stats[i]
        piece = labels[y:y + bh, x:x + bw] == i
        window = padded[y:y + bh + 2 * s, x:x + bw + 2 * s]
        overlap = float((like[y:y + bh, x:x + bw][piece] > 0).mean())  # cloth colours as registered
        reach = cv2.matchTemplate(window, piece.astype(np.float32), cv2.TM_CCORR).max() / area
        if overlap < min_overlap or reach < 0.7 * cloth_level:
            weight[y:y + bh, x:x + bw][piece] = 0.0
    # Is the cloth higher than the table around it at all? (Thickness or folds; a mesh lying exactly
    # on the table, as a synthetic one may, shows nothing and the scores would be noise.)
    used = (depth > 0) & (weight != 0)  # weight: the clipped heights near the cloth, other objects out
    top, rest = weight[used & (like > 0)].astype(np.float64), weight[used & (like <= 0)].astype(np.float64)
    if len(top) < 30 or len(rest) < 30:
        return out
    contrast = float((top.mean() - rest.mean()) / np.sqrt(top.var() / len(top) + rest.var() / len(rest) + 1e-30))
    out["height_contrast"], out["height_difference_m"] = contrast, float(top.mean() - rest.mean())
    total = float(np.maximum(weight, 0.0).sum())
    if total <= 0 or contrast < min_contrast or out["height_difference_m"] < min_thickness:
        return out
    # scores[r, c] = sum_p weight(p) like(p + (c - s, r - s)) / sum_p max(weight(p), 0)
    scores = cv2.matchTemplate(padded, weight, cv2.TM_CCORR) / total
    r, c = np.unravel_index(int(scores.argmax()), scores.shape)
    best, zero = float(scores[r, c]), float(scores[s, s])
    out.update(score=best, score_at_zero=zero)
    if best - zero < min_gain or r in (0, 2 * s) or c in (0, 2 * s):  # a peak on the border is no peak
        return out
    cx, ry = _subpixel(scores, int(r), int(c))
    # Where the evidence sits: the shift is measured there (perspective makes it vary across the image).
    pos = np.maximum(weight, 0.0) * (like > 0)
    ys, xs = np.indices(pos.shape)
    at = [float((pos * xs).sum() / pos.sum()), float((pos * ys).sum() / pos.sum())] if pos.sum() > 0 else None
    out.update(shift_px=[cx - s, ry - s], at_px=at, evidence=True)
    return out


def shift_rotation(shift_px, camera: Camera, at=None) -> np.ndarray:
    """(3, 3) smallest rotation about the camera centre that moves pixel ``at`` (default: the
    principal point) by ``shift_px`` (dx, dy) in the image; pixels near ``at`` move by nearly the
    same for the small angles at stake."""
    k = camera.intrinsics[0].double().numpy()
    u, v = (k[0, 2], k[1, 2]) if at is None else (float(at[0]), float(at[1]))

    def ray(x, y):
        r = np.array([(x - k[0, 2]) / k[0, 0], (y - k[1, 2]) / k[1, 1], 1.0])
        return r / np.linalg.norm(r)

    a, b = ray(u, v), ray(u + float(shift_px[0]), v + float(shift_px[1]))
    axis = np.cross(a, b)
    sin, cos = float(np.linalg.norm(axis)), float(a @ b)
    if sin < 1e-15:
        return np.eye(3)
    return cv2.Rodrigues(axis / sin * math.atan2(sin, cos))[0]


def align_depth_to_colour(rgb: np.ndarray, depth: np.ndarray, camera: Camera, template: Template, *,
                          seed: int = 0, **kwargs) -> tuple[np.ndarray, dict]:
    """Depth re-registered by the rotation of :func:`estimate_depth_shift`'s shift (unchanged when
    there is no evidence), and what was found (``info["rotation_deg"]``: the correction's angle;
    ``info["rotation"]``: its (3, 3) rotation as nested lists, the identity without evidence).

    The depth is resampled by the rotation's homography (:func:`sft.rgbd.io.rotate_depth`); pixels
    that it leaves without depth are 0 (fill them with :func:`sft.rgbd.clean.fill_small_holes`).
    """
    info = estimate_depth_shift(rgb, depth, camera, template, seed=seed, **kwargs)
    info["rotation_deg"] = 0.0
    info["rotation"] = np.eye(3).tolist()
    if not info["evidence"]:
        return depth, info
    rotation = shift_rotation(info["shift_px"], camera, at=info.get("at_px"))
    info["rotation_deg"] = math.degrees(math.acos(np.clip((np.trace(rotation) - 1.0) / 2.0, -1.0, 1.0)))
    info["rotation"] = rotation.tolist()
    return rotate_depth(depth, camera, rotation), info
