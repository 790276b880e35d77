"""Scene understanding for a cloth on a table, seen by a camera whose pose is unknown.

1. The table: the dominant plane of the depth's point cloud (scikit-image's seeded RANSAC).
2. Cloth seeds: the points above the plane, clustered (Open3D ``cluster_dbscan``); a cluster whose
   colours match the template's texture (hue-saturation histograms, OpenCV) seeds the cloth; others
   (a cup, a box, a hand) are kept out.
3. The mask: the pixels on the table whose colours are more likely on the cloth than on this table
   (a two-class hue-saturation likelihood), and OpenCV GrabCut, which grows the seeds over the parts
   of the cloth that lie flat on the table, where depth alone cannot tell cloth from table.
   Connected pieces of a size comparable to the largest are separate cloths: more than one is refused.
4. The world frame: z along the table normal (towards the camera), the origin under the cloth's
   centroid, y along the cloth footprint's longer axis (the template's longer side is y): the
   in-plane pose the methods start from.
5. The scale: the visible surface area of the cloth (the depth triangulated inside the mask) against
   the template's area. It is a lower bound when the cloth folds over itself.

A depth-only frame (no colour image) skips the colours of steps 2 and 3: the largest cluster
above the table is the cloth, and the mask is that cluster alone (closed and opened by a 5 x 5
ellipse). Where the cloth lies flat on the table, depth cannot tell it from the table, so those
parts are missing from the mask (and from the scale); ``info["segmentation"]`` says so.

All lengths are metres (the depth's unit); thresholds are relative to the median depth so that they
hold from 0.3 m to a few metres.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from sft._open3d import o3d
from sft.camera import Camera
from sft.errors import InputError
from sft.rgbd.clean import enclosed_components
from sft.rgbd.io import camera_points
from sft.geometry import face_areas
from sft.template import Template

__all__ = ["Scene", "analyse_scene", "cloth_table_likelihood", "colour_likelihood", "fit_table_plane", "grid_sample", "template_area",
           "texture_histogram", "texture_similarity", "visible_area"]


@dataclass
class Scene:
    """What :func:`analyse_scene` found.

    Attributes:
        plane: (4,) ``n . p + d = 0`` in the camera frame, unit ``n`` towards the camera.
        world_to_camera: (4, 4) table frame (z = 0 the table, z up) -> camera frame, metres.
        mask: (H, W) bool, the cloth.
        heights: (H, W) height above the table (0 where depth is invalid).
        visible_area: the cloth's visible surface area, square metres.
        info: counts and thresholds, for result.json.
    """

    plane: np.ndarray
    world_to_camera: np.ndarray
    mask: np.ndarray
    heights: np.ndarray
    visible_area: float
    info: dict = field(default_factory=dict)


class _PlaneModel:
    """A plane ``n . p + d = 0`` for :func:`skimage.measure.ransac`: the least-squares plane of
    its points (the smallest singular vector about their centroid), residuals the distances."""

    def __init__(self, params: np.ndarray | None = None):
        self.params = params

    @classmethod
    def from_estimate(cls, data: np.ndarray) -> _PlaneModel:
        model = cls()
        model.estimate(data)
        return model

    def estimate(self, data: np.ndarray) -> bool:
        self.params = None
        if len(data) < 3:
            return False
        centre = data.mean(0)
        _, sv, vt = np.linalg.svd(data - centre, full_matrices=False)
        if sv[1] <= 1e-12 * max(sv[0], 1e-300):  # collinear points: no plane
            return False
        n = vt[-1]
        self.params = np.array([*n, -float(n @ centre)])
        return True

    def __bool__(self) -> bool:
        return self.params is not None

    def residuals(self, data: np.ndarray) -> np.ndarray:
        return np.abs(data @ self.params[:3] + self.params[3])


def fit_table_plane(points: np.ndarray, *, distance: float, iterations: int = 1000, seed: int = 0,
                    min_fraction: float = 0.15) -> tuple[np.ndarray, np.ndarray]:
    """RANSAC plane of (N, 3) points (scikit-image's ``ransac``, seeded: the same points give the
    same plane; the plane is the least-squares fit to the best sample's inliers); returns the
    plane (4,) oriented towards the origin (the camera) and the inlier mask (N,).

    Raises:
        InputError: fewer than ``min_fraction`` of the points lie on the best plane.
    """
    import warnings

    from skimage.measure import ransac

    if len(points) < 3:
        raise InputError("no table plane found: fewer than 3 valid depth points")
    pts = np.asarray(points, dtype=np.float64)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "no inliers found" on degenerate clouds: handled below
        model, inliers = ransac(pts, _PlaneModel, min_samples=3, residual_threshold=float(distance),
                                max_trials=int(iterations), stop_probability=0.999, rng=int(seed))
    if model is None or not model or inliers is None:
        raise InputError("no table plane found: the valid depth holds no plane")
    plane = np.asarray(model.params, dtype=np.float64)
    plane /= np.linalg.norm(plane[:3])
    if plane[3] < 0:  # the camera (origin) must be on the positive side
        plane = -plane
    mask = np.asarray(inliers, dtype=bool)
    if mask.mean() < min_fraction:
        raise InputError(f"no table plane found: the best plane holds {100 * mask.mean():.1f}% of the valid depth "
                         f"(at least {100 * min_fraction:.0f}% expected); is the table in view?")
    return plane, mask


def grid_sample(valid: np.ndarray, max_points: int = 40000) -> np.ndarray:
    """(H, W) bool: every ``stride``-th pixel of the grid in both directions, the stride chosen so
    that about ``max_points`` of the ``valid`` pixels remain."""
    stride = max(1, int(np.ceil(np.sqrt(valid.sum() / float(max_points)))))
    sub = np.zeros_like(valid, dtype=bool)
    sub[::stride, ::stride] = True
    return sub


def _hs_histogram(rgb: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
    m = None if mask is None else mask.astype(np.uint8)
    hist = cv2.calcHist([hsv], [0, 1], m, [30, 32], [0, 180, 0, 256])
    return cv2.normalize(hist, hist, 1.0, 0.0, cv2.NORM_L1)


def texture_histogram(template: Template) -> np.ndarray:
    """(30, 32) hue-saturation histogram of the template's texture, summing to 1."""
    return _hs_histogram(np.ascontiguousarray(template.texture.numpy()))


def texture_similarity(rgb: np.ndarray, mask: np.ndarray, texture_hist: np.ndarray) -> float:
    """Bhattacharyya distance (0 = same, 1 = disjoint) between the hue-saturation histograms of the
    masked pixels and of the texture (:func:`texture_histogram`)."""
    return float(cv2.compareHist(_hs_histogram(rgb, mask), texture_hist, cv2.HISTCMP_BHATTACHARYYA))


def colour_likelihood(rgb: np.ndarray, texture: Template | np.ndarray, within: np.ndarray | None = None) -> np.ndarray:
    """(H, W) float32 log of p(colour | cloth) / p(colour | image), clipped to [-3, 3]: the
    hue-saturation histogram of the template's texture (or ``texture``, a :func:`texture_histogram`)
    against that of the image's pixels (those in ``within`` when given)."""
    tex_hist = texture_histogram(texture) if isinstance(texture, Template) else texture
    return _log_ratio(rgb, tex_hist, _hs_histogram(rgb, within))


def _log_ratio(rgb: np.ndarray, cloth_hist: np.ndarray, other_hist: np.ndarray) -> np.ndarray:
    """(H, W) float32 log of each pixel's bin in ``cloth_hist`` over that in ``other_hist`` (two
    :func:`_hs_histogram` s), clipped to [-3, 3]."""
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
    bins = (hsv[..., 0].astype(np.int64) * 30 // 180, hsv[..., 1].astype(np.int64) * 32 // 256)
    ratio = np.maximum(cloth_hist[bins], 1e-9) / np.maximum(other_hist[bins], 1e-9)
    return np.clip(np.log(ratio), -3.0, 3.0).astype(np.float32)


def cloth_table_likelihood(rgb: np.ndarray, texture: Template | np.ndarray, near_table: np.ndarray,
                           seeds: np.ndarray | None = None) -> np.ndarray:
    """(H, W) float32 log of p(colour | cloth) / p(colour | table), clipped to [-3, 3].

    The cloth's hue-saturation histogram is the texture's (``texture``: a template or a
    :func:`texture_histogram`); the table's is that of the ``near_table`` pixels farther than 5% of
    the image's size from the ``seeds`` (the cloth standing above the table), or of all the
    ``near_table`` pixels when fewer than 100 are that far. A two-class ratio: a colour common on
    the cloth but rare on this table scores high even where the cloth covers much of the image.
    """
    tex_hist = texture_histogram(texture) if isinstance(texture, Template) else texture
    h, w = near_table.shape
    table = near_table
    if seeds is not None and seeds.any():
        far = cv2.distanceTransform((~seeds).astype(np.uint8), cv2.DIST_L2, 3) > 0.05 * max(h, w)
        if (near_table & far).sum() >= 100:
            table = near_table & far
    return _log_ratio(rgb, tex_hist, _hs_histogram(rgb, table))


def visible_area(points: np.ndarray, mask: np.ndarray, *, stride: int = 1, max_edge: float = 0.05) -> float:
    """Surface area of the depth triangulated on a ``stride``-pixel grid inside ``mask`` (two
    triangles per grid cell whose four corners are in the mask), skipping cells that straddle a
    depth edge (an edge longer than ``max_edge`` per pixel of stride), scaled up by the mask pixels the cells leave out
    (the border strip and the cells skipped)."""
    p = points[::stride, ::stride]
    m = mask[::stride, ::stride] & (p[..., 2] > 0)
    a, b, c, d = p[:-1, :-1], p[:-1, 1:], p[1:, :-1], p[1:, 1:]
    ok = m[:-1, :-1] & m[:-1, 1:] & m[1:, :-1] & m[1:, 1:]
    edges = np.stack([np.linalg.norm(x - y, axis=-1) for x, y in ((a, b), (a, c), (b, d), (c, d), (b, c))])
    ok &= edges.max(0) < max_edge * stride
    area = 0.5 * (np.linalg.norm(np.cross(b - a, c - a), axis=-1) + np.linalg.norm(np.cross(d - b, c - b), axis=-1))
    if not ok.any():
        return 0.0
    # The cells miss a strip along the mask's border: scale by the pixels the cells stand for.
    covered = ok.sum() * stride * stride
    pixels = (mask & (points[..., 2] > 0)).sum()
    return float(area[ok].sum() * max(1.0, pixels / covered))


def analyse_scene(
    rgb: np.ndarray | None,
    depth: np.ndarray,
    camera: Camera,
    template: Template,
    *,
    metres_per_unit: float | None = None,
    plane_distance: float = 0.01,
    cluster_eps: float = 0.02,
    texture_threshold: float = 0.6,
    seed: int = 0,
    plane: np.ndarray | None = None,
    grabcut_within: np.ndarray | None = None,
    grabcut_scale: float = 1.0,
) -> Scene:
    """Table plane, cloth mask and world frame of one registered RGB-D frame (steps 1-5 of the module notes).

    Args:
        rgb: (H, W, 3) uint8, or None for a depth-only frame (see the module notes).
            depth: (H, W) metres, 0 = invalid. camera: the colour camera.
        template: the cloth (its texture identifies the cloth among the objects on the table; its
            area, with ``metres_per_unit``, bounds the cloth's size).
        metres_per_unit: the template's scale when known; clusters far too small or too large for
            it are not the cloth. ``None``: the size is not used (``--fit-scale``).
        plane_distance, cluster_eps: RANSAC inlier distance and DBSCAN radius, as fractions of the
            median depth.
        texture_threshold: a cluster whose histogram distance to the texture is above this is not
            cloth (used only when several clusters compete).
        plane: (4,) the table plane in the camera frame when it is known (``n . p + d = 0``, unit
            ``n`` towards the camera: a posed frame's z = 0, :mod:`sft.rgbd.posed`); None: found by
            RANSAC.
        grabcut_within: (H, W) bool, where the cloth can be (a sequence's previous mask, grown
            by its motion): GrabCut runs only on the bounding box of it and of the pixels standing
            above the table, and no pixel outside is cloth (faster where the cloth covers a small
            part of the image); None: the whole image.
        grabcut_scale: GrabCut runs on the image resized by this factor, in (0, 1] (its labels
            brought back to full size, the sure cloth and background pixels kept as they are):
            for a frame whose mask is wanted coarser than the camera's pixels (a sequence's
            working image); 1: at full size.

    Raises:
        InputError: no valid depth, no table plane, no cloth found, several cloths in view; for a
            depth-only frame also nothing standing above the table.
    """
    valid = depth > 0
    if valid.sum() < 100:
        raise InputError(f"depth has only {int(valid.sum())} valid pixels; nothing to analyse")
    z_med = float(np.median(depth[valid]))
    pts = camera_points(depth, camera)
    sub = grid_sample(valid)  # RANSAC and DBSCAN on at most ~40k points
    if plane is None:
        plane, _ = fit_table_plane(pts[valid & sub], distance=plane_distance * z_med, seed=seed)
    plane = np.asarray(plane, dtype=np.float64)
    heights = np.where(valid, pts @ plane[:3] + plane[3], 0.0)
    above = valid & (heights > plane_distance * z_med)
    near_table = valid & (np.abs(heights) <= plane_distance * z_med)
    tex_hist = texture_histogram(template)
    info: dict = {"median_depth_m": z_med, "plane": plane.tolist(), "table_fraction": float(near_table.sum() / valid.sum())}

    clusters = _clusters_above(rgb, pts, above, above & sub, heights, tex_hist, eps=cluster_eps * z_med)
    if rgb is None:
        mask, info["segmentation"] = _depth_only_mask(clusters, plane_distance * z_med)
    else:
        seeds = _cloth_seeds(clusters, texture_threshold, valid.shape)
        mask = _grow_seeds(rgb, valid, near_table, valid & (heights < -3 * plane_distance * z_med), seeds, clusters, tex_hist,
                           seed=seed, within=grabcut_within, scale=grabcut_scale)
    info["clusters"] = [{k: v for k, v in c.items() if k != "mask"} for c in clusters]
    mask, info["pieces"] = _one_cloth(mask, valid)
    mask, info["holes_filled"] = _fill_depthless_holes(mask, valid)
    table_to_camera, evals = _table_frame(pts[mask & valid], plane)
    fx = float(camera.intrinsics[0, 0, 0])
    cell = max(1, int(round(0.01 * fx)))  # grid cells of about 1% of the depth: above the noise
    area = visible_area(pts, mask & valid, stride=cell, max_edge=0.05 * z_med / cell)
    info.update({"mask_pixels": int(mask.sum()), "footprint_extent_m": (2 * np.sqrt(np.maximum(evals, 0)) * np.sqrt(3)).tolist(),
                 "visible_area_m2": area})
    if metres_per_unit is not None:
        info["template_area_m2"] = _check_scale(area, template, metres_per_unit)
    return Scene(plane=plane, world_to_camera=table_to_camera, mask=mask, heights=heights, visible_area=area, info=info)


def _clusters_above(rgb: np.ndarray | None, pts: np.ndarray, above: np.ndarray, cand: np.ndarray, heights: np.ndarray,
                    tex_hist: np.ndarray, *, eps: float) -> list[dict]:
    """Step 2: the clusters of the points above the table.

    DBSCAN (radius ``eps`` metres, 8 points) clusters the (H, W, 3) camera points ``pts`` at the
    ``cand`` pixels (the grid-sampled ``above`` ones; fewer than 10: no clusters); every ``above``
    pixel then takes the label of its nearest clustered point within ``eps``. Returns one dict per
    cluster of at least ``max(30, 0.1 % of the image)`` pixels: ``mask`` (H, W) bool, ``pixels``,
    ``texture_distance`` (:func:`texture_similarity` to ``tex_hist``; None without ``rgb``) and
    ``max_height`` (metres).
    """
    h, w = above.shape
    clusters = []
    if cand.sum() >= 10:
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts[cand]))
        labels = np.asarray(pcd.cluster_dbscan(eps=eps, min_points=8))
        if labels.max() >= 0:
            from scipy.spatial import cKDTree

            keep = labels >= 0
            tree = cKDTree(pts[cand][keep])
            dist, idx = tree.query(pts[above], distance_upper_bound=eps)
            full = np.full(int(above.sum()), -1)
            hit = np.isfinite(dist)
            full[hit] = labels[keep][idx[hit]]
            label_image = np.full((h, w), -1)
            label_image[above] = full
            min_pixels = max(30, int(0.001 * h * w))
            for lab in range(labels.max() + 1):
                m = label_image == lab
                if m.sum() < min_pixels:
                    continue
                distance = None if rgb is None else texture_similarity(rgb, m, tex_hist)
                clusters.append({"mask": m, "pixels": int(m.sum()), "texture_distance": distance,
                                 "max_height": float(heights[m].max())})
    return clusters


def _cloth_seeds(clusters: list[dict], texture_threshold: float, shape: tuple[int, int]) -> np.ndarray:
    """Step 2: each cluster marked ``cloth`` (True or False, in place) by its texture distance;
    returns the (H, W) bool pixels of the cloth clusters (the seeds).

    A cluster is cloth when its distance is at most ``min(0.9, max(texture_threshold, best + 0.15))``,
    ``best`` the smallest distance of all: small pieces of cloth have noisy histograms, so those
    close to the best match are accepted too, but never one whose colours share almost nothing
    with the texture.
    """
    seeds = np.zeros(shape, bool)
    if clusters:
        best = min(c["texture_distance"] for c in clusters)
        for c in clusters:
            c["cloth"] = c["texture_distance"] <= min(0.9, max(texture_threshold, best + 0.15))
            if c["cloth"]:
                seeds[c["mask"]] = True
    return seeds


# A cluster that fails the texture test but whose surroundings are at least this share cloth is
# left to GrabCut rather than kept out.
ENCLOSED = 0.5


def _surrounded_by(mask: np.ndarray, inside: np.ndarray, width: int = 3) -> float:
    """The share of the ``width``-pixel ring around the (H, W) bool ``mask`` that is ``inside``."""
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * width + 1, 2 * width + 1))
    ring = cv2.dilate(mask.astype(np.uint8), kernel).astype(bool) & ~mask
    return float(inside[ring].mean()) if ring.any() else 0.0


def _depth_only_mask(clusters: list[dict], threshold_m: float) -> tuple[np.ndarray, str]:
    """The (H, W) bool mask of a depth-only frame: the largest cluster above the table (each
    cluster marked ``cloth`` in place), closed then opened by a 5 x 5 ellipse; and the note that
    says how it was found.

    Raises:
        InputError: no cluster stands above the table.
    """
    if not clusters:
        raise InputError(f"no cloth found from depth alone: nothing stands more than {1000 * threshold_m:.1f} mm above the "
                         "table plane, and a cloth lying flat on the table cannot be told from it without colour "
                         "(give the colour image too)")
    best = max(range(len(clusters)), key=lambda k: clusters[k]["pixels"])
    for k, c in enumerate(clusters):
        c["cloth"] = k == best
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))
    mask = cv2.morphologyEx(clusters[best]["mask"].astype(np.uint8), cv2.MORPH_CLOSE, kernel)
    mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, kernel).astype(bool)
    note = (f"depth only (no colour image): the cloth is the largest of {len(clusters)} object(s) standing more than "
            f"{1000 * threshold_m:.1f} mm above the table plane; parts of it lying flat on the table cannot be told from "
            "the table by depth and are left out of the mask (and of a fitted scale)")
    return mask, note


def _grow_seeds(rgb: np.ndarray, valid: np.ndarray, near_table: np.ndarray, below: np.ndarray, seeds: np.ndarray,
                clusters: list[dict], tex_hist: np.ndarray, *, seed: int = 0, within: np.ndarray | None = None,
                scale: float = 1.0) -> np.ndarray:
    """Step 3: the (H, W) bool cloth mask.

    The pixels ``near_table`` whose colours are at least twice as likely on the cloth as on the
    table (:func:`cloth_table_likelihood`) are probably cloth; OpenCV GrabCut (4 iterations, colour
    models of cloth and table) grows the ``seeds`` (sure cloth) and those over the rest, with the
    pixels ``below`` the table and the ``clusters`` not marked ``cloth`` as sure background, except
    such a cluster whose surroundings are mostly cloth (seeds or probable pixels; marked
    ``enclosed`` in place): a small ridge of the cloth has too few pixels for its histogram to
    match the texture, and GrabCut's colour models decide it. The mask is GrabCut's cloth together
    with the probable pixels (GrabCut's smoothness cuts corners and strips of a many-coloured
    cloth lying flat, where its colour models are weakest), opened by a 3 x 3 ellipse. With
    ``within``, GrabCut sees only the bounding box of ``within`` and the seeds, and everything
    outside it is background. With ``scale`` < 1 GrabCut runs on that box resized by ``scale``
    (area averaging; the labels by nearest pixel), and its cloth is resized back (bilinear,
    thresholded at one half), the sure cloth and background kept from the full-size labels.

    Raises:
        InputError: no cloth pixel to start from, or no background pixel.
    """
    h, w = valid.shape
    gc = np.full((h, w), cv2.GC_PR_BGD, np.uint8)
    likely = near_table & (cloth_table_likelihood(rgb, tex_hist, near_table, seeds) > np.log(2.0))
    y0, y1, x0, x1 = 0, h, 0, w
    if within is not None:
        ys, xs = np.nonzero(within | seeds)
        if len(ys):
            y0, y1, x0, x1 = int(ys.min()), int(ys.max()) + 1, int(xs.min()), int(xs.max()) + 1
        inside = np.zeros((h, w), bool)
        inside[y0:y1, x0:x1] = True
        likely &= inside
    gc[likely] = cv2.GC_PR_FGD
    gc[seeds] = cv2.GC_FGD
    for c in clusters:
        if not c["cloth"]:
            c["enclosed"] = _surrounded_by(c["mask"], seeds | likely) >= ENCLOSED
            if not c["enclosed"]:
                gc[c["mask"]] = cv2.GC_BGD
    gc[below] = cv2.GC_BGD  # below the table: not on it
    if not (gc == cv2.GC_FGD).any() and not (gc == cv2.GC_PR_FGD).any():
        raise InputError("no cloth found: nothing stands above the table plane and no pixel has the template's colours")
    if (gc == cv2.GC_FGD).sum() + (gc == cv2.GC_PR_FGD).sum() > 0.9 * h * w:
        raise InputError("the cloth would cover the whole image: no table or background to tell it from")
    if not ((gc == cv2.GC_BGD) | (gc == cv2.GC_PR_BGD)).any():
        raise InputError("no background pixels: the mask would cover the whole image")
    probable = (gc == cv2.GC_PR_FGD) | (gc == cv2.GC_FGD)
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    cv2.setRNGSeed(seed)
    box = gc[y0:y1, x0:x1].copy()
    if ((box == cv2.GC_BGD) | (box == cv2.GC_PR_BGD)).any():
        image = cv2.cvtColor(np.ascontiguousarray(rgb[y0:y1, x0:x1]), cv2.COLOR_RGB2BGR)
        size = (max(1, int(round(scale * (x1 - x0)))), max(1, int(round(scale * (y1 - y0)))))
        small = None
        if scale < 1.0 and size[0] >= 8 and size[1] >= 8:
            small = cv2.resize(box, size, interpolation=cv2.INTER_NEAREST)
            if not (((small == cv2.GC_BGD) | (small == cv2.GC_PR_BGD)).any()
                    and ((small == cv2.GC_FGD) | (small == cv2.GC_PR_FGD)).any()):
                small = None  # the labels do not survive the resize: at full size
        if small is None:
            cv2.grabCut(image, box, None, bgd, fgd, 4, cv2.GC_INIT_WITH_MASK)
        else:
            cv2.grabCut(cv2.resize(image, size, interpolation=cv2.INTER_AREA), small, None, bgd, fgd, 4,
                        cv2.GC_INIT_WITH_MASK)
            sure = (box == cv2.GC_BGD) | (box == cv2.GC_FGD)
            cloth = ((small == cv2.GC_FGD) | (small == cv2.GC_PR_FGD)).astype(np.float32)
            grown = cv2.resize(cloth, (x1 - x0, y1 - y0), interpolation=cv2.INTER_LINEAR) >= 0.5
            box = np.where(sure, box, np.where(grown, cv2.GC_PR_FGD, cv2.GC_PR_BGD)).astype(np.uint8)
    gc[:] = cv2.GC_BGD
    gc[y0:y1, x0:x1] = box
    mask = (gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD) | probable
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))
    return cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_OPEN, kernel).astype(bool)


def _one_cloth(mask: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, list[int]]:
    """Step 3: the largest 8-connected piece of the (H, W) bool ``mask``, and the pixel counts of
    the five largest pieces.

    Raises:
        InputError: an empty mask; another piece of at least 0.3 times the largest's size (several
            cloths); a piece covering the whole image; fewer than 50 of its pixels with depth.
    """
    count, labels_cc, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if count <= 1:
        raise InputError("no cloth found: the segmentation came out empty")
    areas = stats[1:, cv2.CC_STAT_AREA]
    order = np.argsort(-areas)
    big = [int(i) + 1 for i in order if areas[i] >= 0.3 * areas[order[0]]]
    pieces = [int(a) for a in areas[order[:5]]]
    if len(big) > 1:
        raise InputError(f"several cloths in view: {len(big)} separate pieces of {', '.join(str(int(areas[i - 1])) for i in big)} "
                         "pixels; crop the images to one cloth")
    mask = labels_cc == big[0]
    if mask.all():
        raise InputError("the cloth mask covers the whole image")
    if (mask & valid).sum() < 50:
        raise InputError("no cloth found: the cloth mask holds fewer than 50 pixels with depth")
    return mask, pieces


def _fill_depthless_holes(mask: np.ndarray, valid: np.ndarray, *, max_valid: float = 0.1) -> tuple[np.ndarray, int]:
    """Step 3: the (H, W) bool ``mask`` with its holes (background pieces it encloses, 4-connected)
    that have almost no depth (at most ``max_valid`` of their pixels valid) made cloth, and the
    number of pixels so added. The sensor dropped the depth there; a hole through which the table
    is seen has the table's depth and stays."""
    labels, enclosed = enclosed_components(~mask)  # what reaches the border is outside the cloth
    out = mask.copy()
    for i, _ in enclosed:
        hole = labels == i
        if valid[hole].mean() <= max_valid:
            out |= hole
    return out, int(out.sum() - mask.sum())


def _table_frame(cloth_pts: np.ndarray, plane: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Step 4: the (4, 4) table frame -> camera transform and the (2,) variances of the footprint
    along its axes (ascending).

    z is the plane's normal (towards the camera), the origin is the (N, 3) cloth points' centroid
    dropped onto the plane, y the longer axis of their footprint on the plane (the larger
    eigenvector of its covariance), x = y x z, its sign chosen so that x points along the camera's x.
    """
    n = plane[:3]
    centroid = cloth_pts.mean(0)
    origin = centroid - (centroid @ n + plane[3]) * n
    flat = cloth_pts - np.outer(cloth_pts @ n + plane[3], n) - origin
    ex = np.array([1.0, 0.0, 0.0]) - n[0] * n
    ex /= np.linalg.norm(ex)
    ey = np.cross(n, ex)
    uv = np.stack([flat @ ex, flat @ ey], 1)
    evals, evecs = np.linalg.eigh(np.cov(uv.T))
    major = evecs[:, 1]  # longer axis -> world y
    y_axis = major[0] * ex + major[1] * ey
    x_axis = np.cross(y_axis, n)
    if x_axis @ np.array([1.0, 0.0, 0.0]) < 0:  # deterministic sign: world x roughly along image x
        x_axis, y_axis = -x_axis, -y_axis
    table_to_camera = np.eye(4)
    table_to_camera[:3, 0], table_to_camera[:3, 1], table_to_camera[:3, 2], table_to_camera[:3, 3] = x_axis, y_axis, n, origin
    return table_to_camera, evals


def _check_scale(area: float, template: Template, metres_per_unit: float) -> float:
    """Step 5: the template's area in square metres at ``metres_per_unit``.

    Raises:
        InputError: the visible ``area`` (square metres) is below 0.05 or above 2 times it.
    """
    t_area = template_area(template) * metres_per_unit**2
    if not 0.05 * t_area <= area <= 2.0 * t_area:
        raise InputError(f"the cloth in view has {area:.4g} m^2 of visible surface but the template covers {t_area:.4g} m^2 "
                         f"at {metres_per_unit:g} m per unit: give a template of the cloth's size (`sft template grid`), "
                         "its scale (--scale), or --fit-scale")
    return t_area


def template_area(template: Template) -> float:
    """Surface area of the template at rest, in square template units."""
    return float(face_areas(template.verts[None].double(), template.faces).sum())
