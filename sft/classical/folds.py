"""Flat-fold starts from texture matches: the cloth as a few rigid pieces lying on the table.

Longer than 400 lines on purpose: the module is one concept, the flat-fold starts; the RANSAC pieces
and the silhouette-scored single folds share the planar motions and are combined by
:func:`fold_candidates`.

A settled cloth that was folded is, to first order, *piecewise isometric and flat*: each piece of
the template lies on the table moved by a planar rigid motion, proper where the cloth shows its
front, a reflection where a flap was turned over and shows its back (the matches found on the
mirrored texture, :func:`sft.classical.matching.texture_matches`). Two pieces meet along a fold line, the
points that both motions take to the same place.

:func:`fold_starts` finds those motions in the matches by sequential RANSAC (each motion from two
matches, the largest consensus first), splits the template between them along the fold line, and
returns the shapes: starts for the refinement where the network's prediction (trained on few
folded pairs) fills the silhouette with an unfolded, squashed cloth whose texture is in the wrong
place, or is turned the wrong way round.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from sft.geometry.correspondences import Matches
from sft.template import Template

__all__ = ["PlanarMotion", "fit_planar_motions", "fold_starts", "fold_line_starts", "fold_candidates",
           "symmetric_relabelings", "landmark_inliers"]

_FLIP = np.diag([1.0, -1.0])


@dataclass(frozen=True)
class PlanarMotion:
    """``x -> R (S x) + t`` on the table plane, ``S`` the reflection y -> -y when ``mirrored``.

    Attributes: ``rotation`` (2, 2), ``translation`` (2,), ``mirrored``, ``height`` (the median
    height of its matches), ``inliers`` (indices into the matches it explains).
    """

    rotation: np.ndarray
    translation: np.ndarray
    mirrored: bool
    height: float
    inliers: np.ndarray

    def linear(self) -> np.ndarray:
        return self.rotation @ _FLIP if self.mirrored else self.rotation

    def apply(self, xy: np.ndarray) -> np.ndarray:
        return xy @ self.linear().T + self.translation


def _is_flat(template: Template) -> bool:
    """Whether the template's rest shape lies in a plane z = const (the flat-fold model needs it)."""
    z = template.verts[:, 2].double().numpy()
    return bool(np.ptp(z) <= 1e-6 * template.shorter_side)


def _lifted(xy: np.ndarray, z: np.ndarray | float, template: Template) -> torch.Tensor:
    """(V, 3) shape in the template's dtype from planar positions (V, 2) and heights."""
    z = np.broadcast_to(np.asarray(z, np.float64), (len(xy),))
    return torch.as_tensor(np.concatenate([xy, z[:, None]], 1), dtype=template.verts.dtype)


def _kabsch_2d(p: np.ndarray, q: np.ndarray, mirrored: bool) -> tuple[np.ndarray, np.ndarray]:
    """Rotation and translation with q ~ R S p + t, least squares."""
    ps = p @ _FLIP if mirrored else p
    pc, qc = ps.mean(0), q.mean(0)
    h = (ps - pc).T @ (q - qc)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    r = vt.T @ np.diag([1.0, d]) @ u.T
    return r, qc - pc @ r.T


def fit_planar_motions(p: np.ndarray, q: np.ndarray, mirrored: np.ndarray, *, tolerance: float,
                       max_motions: int = 3, min_inliers: int = 3, min_flap_inliers: int = 2, trials: int = 200,
                       seed: int = 0) -> list[PlanarMotion]:
    """Sequential RANSAC of planar rigid motions taking template points ``p`` to observed ``q``.

    Args:
        p: (M, 2) matched points on the flat template (rest x, y).
        q: (M, 3) observed world points (table plane z = 0).
        mirrored: (M,) whether each match came from the cloth's back (fits reflections only).
        tolerance: inlier distance (world units).
        max_motions: at most this many motions, largest consensus first.
        min_inliers: the first motion needs this many matches ...
        min_flap_inliers: ... a later one of the other handedness this many (a turned-over flap
            shows few matches: its back is matched on the mirrored texture, and it is small).
    """
    p, q, mirrored = np.asarray(p, np.float64), np.asarray(q, np.float64), np.asarray(mirrored, bool)
    if p.ndim != 2 or p.shape[1] != 2 or q.shape != (len(p), 3) or mirrored.shape != (len(p),):
        raise ValueError(f"expected p (M, 2), q (M, 3), mirrored (M,), got {p.shape}, {q.shape}, {mirrored.shape}")
    if tolerance <= 0:
        raise ValueError(f"tolerance must be positive, got {tolerance}")
    rng = np.random.default_rng(seed)
    left = np.arange(len(p))
    motions: list[PlanarMotion] = []
    while len(motions) < max_motions:
        best = None
        for flip in (False, True):
            pool = left[mirrored[left] == flip]
            need = min_flap_inliers if motions and flip != motions[0].mirrored else min_inliers
            if len(pool) < max(2, need):
                continue
            pairs = {tuple(sorted(rng.choice(pool, 2, replace=False))) for _ in range(trials)}
            for a, b in pairs:
                # Two matches fix a motion; they must be as far apart on the table as on the cloth.
                if abs(np.linalg.norm(q[a, :2] - q[b, :2]) - np.linalg.norm(p[a] - p[b])) > tolerance:
                    continue
                r, t = _kabsch_2d(p[[a, b]], q[[a, b], :2], flip)
                ps = p[pool] @ _FLIP if flip else p[pool]
                inl = pool[np.linalg.norm(ps @ r.T + t - q[pool, :2], axis=1) < tolerance]
                if len(inl) >= need and (best is None or len(inl) > len(best[0])):
                    best = (inl, flip)
        if best is None:
            break
        inl, flip = best
        r, t = _kabsch_2d(p[inl], q[inl, :2], flip)
        ps = p[inl] @ _FLIP if flip else p[inl]
        inl = inl[np.linalg.norm(ps @ r.T + t - q[inl, :2], axis=1) < tolerance]
        motions.append(PlanarMotion(r, t, flip, float(np.median(q[inl, 2])), inl))
        left = np.setdiff1d(left, inl)
    return motions


def _fold_side(base: PlanarMotion, flap: PlanarMotion, xy: np.ndarray, flap_points: np.ndarray) -> np.ndarray | None:
    """(V,) True for the template points on the flap's side of the fold line, or None when the two
    motions do not meet along a line (both proper or both reflections)."""
    if base.mirrored == flap.mirrored:
        return None
    # G = base^-1 o flap is a reflection (or glide reflection) of the template; its axis is the fold.
    lin = base.linear().T @ flap.linear()
    off = base.linear().T @ (flap.translation - base.translation)
    mids = lambda x: 0.5 * (x + x @ lin.T + off)  # noqa: E731  (midpoints lie on the axis)
    a, b = mids(np.zeros(2)), mids(np.array([1.0, 0.0]))
    if np.linalg.norm(b - a) < 1e-9:
        b = mids(np.array([0.0, 1.0]))
    d = (b - a) / max(np.linalg.norm(b - a), 1e-12)
    normal = np.array([-d[1], d[0]])
    side = (xy - a) @ normal
    flap_side = np.sign(np.median((flap_points - a) @ normal)) or 1.0
    return side * flap_side > 0


def _matched_rest_points(matches: Matches, template: Template) -> np.ndarray:
    """(M', 2) rest positions on the flat template of the matches that have depth."""
    return matches.surface_points(template.verts.double().numpy(), template.faces.numpy())[matches.has_depth, :2]


def _pieces(motions: list[PlanarMotion], p: np.ndarray, template: Template) -> list[torch.Tensor]:
    """The shapes of :func:`fold_starts` from its motions (``p``: the matched rest points)."""
    xy = template.verts[:, :2].double().numpy()
    base = motions[0]
    starts = [_lifted(base.apply(xy), max(base.height, 0.0), template)]
    for flap in motions[1:]:
        on_flap = _fold_side(base, flap, xy, p[flap.inliers])
        if on_flap is None or not on_flap.any() or on_flap.all():
            continue
        out = np.where(on_flap[:, None], flap.apply(xy), base.apply(xy))
        starts.append(_lifted(out, np.where(on_flap, max(flap.height, base.height), max(base.height, 0.0)), template))
    return starts


def _fold_motions(matches: Matches, template: Template, tolerance: float, seed: int) -> tuple[np.ndarray, list[PlanarMotion]]:
    """The matched rest points and the planar motions that :func:`fold_starts` builds from."""
    ok = matches.has_depth
    if ok.sum() < 3:
        return np.zeros((0, 2)), []
    p = _matched_rest_points(matches, template)
    return p, fit_planar_motions(p, matches.points[ok], matches.mirrored[ok], tolerance=tolerance, seed=seed)


def fold_starts(matches: Matches, template: Template, *, tolerance: float | None = None,
                seed: int = 0) -> list[torch.Tensor]:
    """Flat-fold shapes (each (V, 3)) that explain the texture matches; [] without enough matches.

    The first is the whole template moved by the motion with the most matches (it turns a cloth
    that is the wrong way round); with a second motion of the other handedness, the template is cut
    along their fold line and each side moved by its own motion, the flap at its matches' height.

    Args:
        tolerance: RANSAC inlier distance (default 5% of the template's shorter side).
    """
    if not isinstance(matches, Matches):
        raise TypeError(f"matches must be sft.geometry.correspondences.Matches, got {type(matches).__name__}")
    if matches.has_depth.sum() < 3:
        return []
    if not _is_flat(template):
        raise ValueError("fold_starts needs a flat template (rest z constant); this one's rest shape is not flat")
    tolerance = 0.05 * template.shorter_side if tolerance is None else tolerance
    p, motions = _fold_motions(matches, template, tolerance, seed)
    return _pieces(motions, p, template) if motions else []


def landmark_inliers(verts: torch.Tensor, matches: Matches, template: Template, tolerance: float) -> int:
    """How many matches (with depth) lie within ``tolerance`` of their surface point on ``verts``."""
    ok = matches.has_depth
    if not ok.any():
        return 0
    pts = matches.surface_points(verts.detach().double().numpy(), template.faces.numpy())[ok]
    return int((np.linalg.norm(pts - matches.points[ok], axis=1) < tolerance).sum())


def _clip(poly: np.ndarray, normal: np.ndarray, offset: float) -> np.ndarray:
    """The convex polygon (K, 2) cut to the half-plane ``x . normal <= offset`` (Sutherland-Hodgman)."""
    out = []
    side = poly @ normal - offset
    for k in range(len(poly)):
        a, b, sa, sb = poly[k], poly[(k + 1) % len(poly)], side[k], side[(k + 1) % len(poly)]
        if sa <= 0:
            out.append(a)
        if (sa <= 0) != (sb <= 0):
            out.append(a + (b - a) * (sa / (sa - sb)))
    return np.array(out).reshape(-1, 2)


def _reflect(xy: np.ndarray, normal: np.ndarray, offset: float) -> np.ndarray:
    return xy - 2.0 * ((xy @ normal) - offset)[..., None] * normal


def _rest_outline(template: Template) -> np.ndarray:
    """(K, 2) the convex hull of the flat template: its outline when rectangular; for other outlines an
    approximation, which only makes the fold-line scores rougher."""
    import cv2

    xy = template.verts[:, :2].double().numpy()
    hull = cv2.convexHull(xy.astype(np.float32)).reshape(-1, 2).astype(np.float64)
    return hull


def _plane_homography(obs, motion: PlanarMotion, z: float) -> np.ndarray:
    """(3, 3) map from flat-template points (x, y, 1) to homogeneous pixels, through ``motion``
    onto the plane at height ``z`` and the observation's camera."""
    k = obs.camera.intrinsics[0].double().numpy()
    w2c = obs.camera.world_to_camera[0].double().numpy()
    lin = motion.linear()
    to_world = np.zeros((4, 3))  # (x, y, 1) -> (X, Y, z, 1)
    to_world[:2, :2], to_world[:2, 2] = lin, motion.translation
    to_world[2, 2], to_world[3, 2] = z, 1.0
    return k @ w2c[:3] @ to_world


def _to_pixels(h: np.ndarray, xy: np.ndarray) -> np.ndarray:
    q = np.concatenate([xy, np.ones((len(xy), 1))], 1) @ h.T
    return q[:, :2] / np.clip(q[:, 2:], 1e-9, None)


def _moved(base: PlanarMotion, dx: float, dy: float, dtheta: float, pivot: np.ndarray) -> PlanarMotion:
    """``base`` turned by ``dtheta`` about the world point ``pivot``, then shifted by (dx, dy)."""
    r = _rot2(dtheta)
    return PlanarMotion(r @ base.rotation, r @ (base.translation - pivot) + pivot + np.array([dx, dy]), base.mirrored,
                        base.height, base.inliers)


def _rot2(a: float) -> np.ndarray:
    return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])


def fold_line_starts(obs, template: Template, base: PlanarMotion, matches: Matches | None = None, *,
                     angles: int = 48, offsets: int = 24, top: int = 2, polish: int = 6, min_flap: float = 0.05,
                     tolerance: float | None = None) -> list[torch.Tensor]:
    """Single-fold shapes found by their silhouette: the template, moved by ``base``, folded along
    a straight line so that one side lies turned over on the other.

    Every fold line on a grid (``angles`` directions over 360 degrees, ``offsets`` positions across
    the template) is scored by the intersection over union of its silhouette (two convex polygons,
    filled at the image's resolution) with the observed mask, plus a quarter of the share of the
    texture matches that the folded cloth explains (within ``tolerance``, default 5% of the shorter
    side). Folds turning over less than ``min_flap`` of the area are left out. The ``polish`` best
    are then improved by a pattern search over the line and the base placement together (a fold
    shrinks the footprint, so a placement fitted to the unfolded cloth is off). Returns the ``top``
    best shapes (V, 3), best first, the flap 2% of the shorter side above the rest.
    """
    import cv2

    if not _is_flat(template):
        raise ValueError("fold_line_starts needs a flat template (rest z constant); this one's rest shape is not flat")
    scale = template.shorter_side
    tolerance = 0.05 * scale if tolerance is None else tolerance
    rest = template.verts.double().numpy()
    xy = rest[:, :2]
    outline = _rest_outline(template)
    area = cv2.contourArea(outline.astype(np.float32))
    mask = obs.mask[0].cpu().numpy().astype(bool)
    if not mask.any():
        return []
    z0 = max(base.height, 0.0)
    if matches is not None and matches.has_depth.any():
        ok = matches.has_depth
        mp = _matched_rest_points(matches, template)
        mq, mflap = matches.points[ok, :2], matches.mirrored[ok] != base.mirrored
    else:
        mp, mq, mflap = np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, bool)
    canvas = np.zeros(mask.shape, np.uint8)
    centre = outline.mean(0)
    reach = np.linalg.norm(outline - centre, axis=1).max()
    pivot = base.apply(centre[None])[0]

    def score(motion: PlanarMotion, theta: float, offset: float) -> float:
        normal = np.array([np.cos(theta), np.sin(theta)])
        stay = _clip(outline, normal, offset)  # side <= offset stays, the rest turns over
        flap = _clip(outline, -normal, -offset)
        if len(stay) < 3 or len(flap) < 3 or cv2.contourArea(flap.astype(np.float32)) < min_flap * area:
            return -np.inf
        hom = _plane_homography(obs, motion, z0)
        canvas[:] = 0
        for poly in (stay, _reflect(flap, normal, offset)):
            cv2.fillConvexPoly(canvas, np.round(_to_pixels(hom, poly) * 16).astype(np.int32), 1, shift=4)
        drawn = canvas.view(bool)
        iou = np.count_nonzero(drawn & mask) / max(np.count_nonzero(drawn | mask), 1)
        explained = 0.0
        if len(mp):
            on_flap = mp @ normal > offset
            pred = motion.apply(np.where(on_flap[:, None], _reflect(mp, normal, offset), mp))
            explained = ((np.linalg.norm(pred - mq, axis=1) < tolerance) & (on_flap == mflap)).mean()
        return iou + 0.25 * explained

    scored = []
    for theta in np.arange(angles) * (2 * np.pi / angles):
        c = float(centre @ np.array([np.cos(theta), np.sin(theta)]))
        for offset in c + np.linspace(-reach, reach, offsets + 2)[1:-1]:
            value = score(base, theta, offset)
            if np.isfinite(value):
                scored.append((value, theta, offset))
    scored.sort(key=lambda t: -t[0])
    # Pattern search: (dx, dy, dtheta) of the base about its centre, then the line's angle and offset.
    steps0 = np.array([0.05 * scale, 0.05 * scale, np.radians(4.0), np.radians(4.0), 0.05 * scale])
    polished = []
    for value, theta, offset in scored[:polish]:
        x = np.array([0.0, 0.0, 0.0, theta, offset])
        steps = steps0.copy()
        for _ in range(5):  # halvings
            improved = True
            while improved:
                improved = False
                for k in range(5):
                    for sign in (1.0, -1.0):
                        y = x.copy()
                        y[k] += sign * steps[k]
                        v = score(_moved(base, y[0], y[1], y[2], pivot), y[3], y[4])
                        if v > value + 1e-9:
                            x, value, improved = y, v, True
            steps /= 2
        polished.append((value, x))
    polished.sort(key=lambda t: -t[0])
    starts = []
    for _, x in polished[:top]:
        motion = _moved(base, x[0], x[1], x[2], pivot)
        normal = np.array([np.cos(x[3]), np.sin(x[3])])
        on_flap = xy @ normal > x[4]
        out = motion.apply(np.where(on_flap[:, None], _reflect(xy, normal, x[4]), xy))
        starts.append(_lifted(out, np.where(on_flap, z0 + 0.02 * scale, z0), template))
    return starts


def fold_candidates(obs, template: Template, prediction: torch.Tensor, matches: Matches, *,
                    tolerance: float | None = None, seed: int = 0) -> list[tuple[str, torch.Tensor]]:
    """Other starts for a refinement whose start ``prediction`` (V, 3) may be folded wrongly.

    Named shapes (V, 3): ``symmetry-k``, the prediction with its texture turned by the template's
    symmetries; ``pieces-k``, :func:`fold_starts` from the matches; and for each base placement
    (the matches' main motion, and the rigid planar fit to the prediction under each symmetry),
    ``flat-b`` and its best single folds ``fold-b-k`` (:func:`fold_line_starts`). A template whose
    rest shape is not flat (a mesh brought by the user) has none of these: [].
    """
    if not _is_flat(template):
        return []
    tolerance = 0.05 * template.shorter_side if tolerance is None else tolerance
    rest_xy = template.verts[:, :2].double().numpy()
    relabelled = symmetric_relabelings(prediction, template)
    out = [(f"symmetry-{k}", v) for k, v in enumerate(relabelled)]
    p, motions = _fold_motions(matches, template, tolerance, seed)
    out += [(f"pieces-{k}", v) for k, v in enumerate(_pieces(motions, p, template) if motions else [])]
    bases = motions[:1]  # the matches' main motion
    height = float(np.median(prediction[:, 2].double().numpy()))
    for shape in [prediction] + relabelled:
        pred_xy = shape[:, :2].double().numpy()
        fits = []
        for mirrored in (False, True):
            r, t = _kabsch_2d(rest_xy, pred_xy, mirrored)
            err = np.linalg.norm((rest_xy @ _FLIP if mirrored else rest_xy) @ r.T + t - pred_xy, axis=1).mean()
            fits.append((err, PlanarMotion(r, t, mirrored, height, np.zeros(0, np.int64))))
        # The handedness that fits: a flat cloth seen from its back is the mirrored motion.
        bases.append(min(fits, key=lambda f: f[0])[1])
    for b, base in enumerate(bases):
        out.append((f"flat-{b}", _lifted(base.apply(rest_xy), max(base.height, 0.0), template)))
        out += [(f"fold-{b}-{k}", v) for k, v in enumerate(fold_line_starts(obs, template, base, matches, tolerance=tolerance))]
    # The matches' main motion is also pieces-0: keep the first of equal shapes.
    unique: list[tuple[str, torch.Tensor]] = []
    for name, v in out:
        if not any(torch.equal(v, u) for _, u in unique):
            unique.append((name, v))
    return unique


def symmetric_relabelings(verts: torch.Tensor, template: Template) -> list[torch.Tensor]:
    """The shape ``verts`` (V, 3) with its vertices renamed by the flat template's symmetries that
    map vertices onto vertices (a rectangle's half turn and its two mirror lines): the same
    surface with the texture placed the other way round. The identity is not included."""
    from scipy.spatial import cKDTree

    if not _is_flat(template):
        return []
    xy = template.verts[:, :2].double().numpy()
    centre = 0.5 * (xy.min(0) + xy.max(0))
    local = xy - centre
    tree = cKDTree(local)
    out = []
    for sign in ((-1.0, -1.0), (-1.0, 1.0), (1.0, -1.0)):
        dist, j = tree.query(local * np.array(sign))
        if dist.max() < 1e-6 * template.shorter_side:
            out.append(verts[torch.as_tensor(j)])
    return out
