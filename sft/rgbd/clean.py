"""Depth cleaning with OpenCV: flying pixels, speckle noise and small holes.

Time-of-flight and stereo depth put "flying pixels" between a foreground edge and the background
(a mix of both depths that belongs to neither surface), leave holes where the surface is seen at a
grazing angle, and add noise that grows with distance. All functions take and return (H, W) float32
z-depth with 0 as invalid.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["remove_flying_pixels", "enclosed_components", "fill_small_holes", "smooth_depth", "clean_depth"]


def _check(depth: np.ndarray) -> np.ndarray:
    if not isinstance(depth, np.ndarray) or depth.ndim != 2:
        raise ValueError(f"depth must be an (H, W) array, got {getattr(depth, 'shape', type(depth).__name__)}")
    return np.ascontiguousarray(depth, dtype=np.float32)


def remove_flying_pixels(depth: np.ndarray, *, relative_jump: float = 0.02) -> np.ndarray:
    """Invalidate pixels whose depth lies strictly between their 3 x 3 neighbours' nearest and
    farthest by more than ``relative_jump x depth`` on both sides: points hanging between two
    surfaces. Pixels on either side of a true edge are kept (one side of the gap is near them)."""
    d = _check(depth)
    valid = d > 0
    kernel = np.ones((3, 3), np.uint8)
    # Invalid neighbours must not count as near or far.
    near = cv2.erode(np.where(valid, d, np.inf).astype(np.float32), kernel, borderType=cv2.BORDER_REPLICATE)
    far = cv2.dilate(np.where(valid, d, 0).astype(np.float32), kernel, borderType=cv2.BORDER_REPLICATE)
    gap = relative_jump * d
    flying = valid & (d - near > gap) & (far - d > gap)
    return np.where(flying, 0.0, d).astype(np.float32)


def enclosed_components(binary: np.ndarray) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """The 4-connected pieces of the (H, W) bool ``binary`` that do not reach the image's border
    (holes that the rest encloses): the (H, W) int label image and ``(label, pixel count)`` of each."""
    count, labels, stats, _ = cv2.connectedComponentsWithStats(binary.astype(np.uint8), connectivity=4)
    h, w = binary.shape
    enclosed = []
    for i in range(1, count):
        x, y, bw, bh, area = stats[i]
        if not (x == 0 or y == 0 or x + bw == w or y + bh == h):
            enclosed.append((i, int(area)))
    return labels, enclosed


def fill_small_holes(depth: np.ndarray, *, max_area: int = 64) -> np.ndarray:
    """Fill holes of at most ``max_area`` pixels that valid depth surrounds (not those open to the
    image border) by inpainting (OpenCV Navier-Stokes); larger holes stay 0: what is behind them is
    unknown."""
    d = _check(depth)
    labels, enclosed = enclosed_components(d <= 0)
    fill = np.zeros(d.shape, np.uint8)
    for i, area in enclosed:
        if area <= max_area:
            fill[labels == i] = 1
    if not fill.any():
        return d
    filled = cv2.inpaint(d, fill, 3, cv2.INPAINT_NS)
    return np.where(fill > 0, filled, d).astype(np.float32)


def smooth_depth(depth: np.ndarray, *, diameter: int = 5, relative_sigma: float = 0.01) -> np.ndarray:
    """Edge-preserving bilateral smoothing; the range sigma is ``relative_sigma`` x the median depth
    so that the filter does not mix across depth edges (nor with invalid zeros)."""
    d = _check(depth)
    valid = d > 0
    if not valid.any():
        return d
    sigma = float(relative_sigma * np.median(d[valid]))
    out = cv2.bilateralFilter(d, diameter, sigma, diameter / 2.0)
    return np.where(valid, out, 0.0).astype(np.float32)


def clean_depth(depth: np.ndarray, *, flying: bool = True, holes: bool = True, smooth: bool = True,
                max_hole_area: int = 64) -> np.ndarray:
    """Flying pixels out, then small holes filled, then bilateral smoothing."""
    d = _check(depth)
    if flying:
        d = remove_flying_pixels(d)
    if holes:
        d = fill_small_holes(d, max_area=max_hole_area)
    if smooth:
        d = smooth_depth(d)
    return d
