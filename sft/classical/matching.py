"""Texture correspondences: OpenCV SIFT between the template's texture and the observed RGB.

Each match ties an observed pixel to a point on the template surface (a face and barycentric
coordinates, found through the UV map) and, where the depth is valid, to a 3D world point.

Choices made for small views of the cloth (a few thousand pixels):
- descriptors in opponent colours (one SIFT descriptor per channel, R - G, R + G - 2B and
  R + G + B, at keypoints found in grey): the textured cloth's colours tell apart features that
  look alike in grey, so more of the matches are right and more survive; ``'gray'`` keeps the
  plain SIFT descriptor;
- the observed image is enlarged before detection (``MatchSettings.upscale``, 3x by default: more raw
  matches than at its own size);
- the texture is detected at a few scales around the cloth's apparent size (the mask area against
  the texture area, rounded to an eighth of an octave), since its fine grain is invisible in the
  observation; its features at each scale are kept for the next call (most of a call's time);
- the ratio test compares the best match against the best one that lies elsewhere on the cloth
  (more than ``distinct_uv`` away in UV), because one texture feature found at two scales would
  otherwise veto itself;
- the back of a fold shows the texture mirrored, and SIFT is not mirror-invariant: the mirrored
  texture is matched too;
- a geometric check drops matches that break inextensibility (two surface points can be no further
  apart in space than along the cloth) and, without depth, those that disagree with the local affine
  map fitted to their neighbours.
"""

from __future__ import annotations

import hashlib
import zipfile
from collections import OrderedDict
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np
import torch

from sft.errors import InputError
from sft.geometry.correspondences import Matches
from sft.io import atomic_save_npz, cache_dir
from sft.observation import Observation
from sft.settings import Settings, check_bool, check_choice, check_int, check_positive, check_range
from sft.template import Template
from sft.texture import rgb_to_uint8

__all__ = ["MatchSettings", "texture_matches", "uv_to_surface"]


def _empty(counts: dict) -> Matches:
    return Matches(np.zeros((0, 2)), np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, bool), counts)


def uv_to_surface(template: Template, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Locate UV points on the template: (N,) face index (-1 outside every face) and (N, 3) barycentrics.

    Works for any triangle mesh with UVs: the UV triangles are rasterised into a face-id map at the
    texture's resolution, the barycentrics computed exactly in UV space, and the few points whose
    texel was cut by an edge (a negative barycentric) are looked up in every face.
    """
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    faces = template.faces.numpy()
    tri_uv = template.uvs.double().numpy()[faces]  # (F, 3, 2)
    h, w = (int(x) for x in template.texture.shape[:2])
    face_map = _face_map(tri_uv.tobytes(), len(faces), h, w)
    px = np.clip(np.floor(_uv_to_pixels(uv, h, w)).astype(np.int64), 0, [w - 1, h - 1])
    face = face_map[px[:, 1], px[:, 0]].astype(np.int64)
    bary = np.zeros((len(uv), 3))
    ok = face >= 0
    bary[ok] = _barycentric(uv[ok], tri_uv[face[ok]])
    # The map is exact but for texels cut by an edge; search every face for those points.
    unsure = np.nonzero(~ok | (bary < -1e-9).any(1))[0]
    if len(unsure):
        bc = _barycentric(np.repeat(uv[unsure], len(faces), axis=0), np.tile(tri_uv, (len(unsure), 1, 1)))
        bc = bc.reshape(len(unsure), len(faces), 3)
        worst = bc.min(-1)
        best = worst.argmax(1)
        inside = worst[np.arange(len(unsure)), best] >= -1e-9
        face[unsure] = np.where(inside, best, -1)
        bary[unsure] = np.where(inside[:, None], bc[np.arange(len(unsure)), best], 0.0)
    bary = np.clip(bary, 0.0, None)
    bary /= bary.sum(1, keepdims=True).clip(min=1e-12)
    return face, bary


def _uv_to_pixels(uv: np.ndarray, h: int, w: int) -> np.ndarray:
    """(..., 2) texture pixel coordinates (x right, y down) of UV points (..., 2) (``v`` up)."""
    return np.stack([uv[..., 0] * w, (1.0 - uv[..., 1]) * h], -1)


@lru_cache(maxsize=8)
def _face_map(tri_uv_bytes: bytes, num_faces: int, h: int, w: int) -> np.ndarray:
    """(h, w) int32 read-only map of the face whose UV triangle covers each texel (-1: none).

    Rasterised once per UV layout and texture size (the key is the layout's bytes): every fit of
    one cloth looks its matches up in the same map.
    """
    tri_uv = np.frombuffer(tri_uv_bytes, dtype=np.float64).reshape(num_faces, 3, 2)
    face_map = np.full((h, w), -1, np.int32)
    for f, corners in enumerate(_uv_to_pixels(tri_uv, h, w)):
        cv2.fillConvexPoly(face_map, np.round(corners * 16).astype(np.int32), int(f), lineType=cv2.LINE_8, shift=4)
    face_map.setflags(write=False)
    return face_map


def _barycentric(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """(N, 3) barycentrics of 2D points p (N, 2) in triangles tri (N, 3, 2); NaN-free (degenerate -> -1)."""
    m = np.stack([tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]], -1)  # (N, 2, 2)
    det = m[:, 0, 0] * m[:, 1, 1] - m[:, 0, 1] * m[:, 1, 0]
    d = p - tri[:, 0]
    safe = np.where(np.abs(det) > 1e-14, det, 1.0)
    l1 = (d[:, 0] * m[:, 1, 1] - d[:, 1] * m[:, 0, 1]) / safe
    l2 = (m[:, 0, 0] * d[:, 1] - m[:, 1, 0] * d[:, 0]) / safe
    out = np.stack([1.0 - l1 - l2, l1, l2], 1)
    out[np.abs(det) <= 1e-14] = -1.0
    return out


_DESCRIPTORS = ("opponent", "gray")


def _gray(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)


def _opponent(rgb: np.ndarray) -> list[np.ndarray]:
    """The three opponent colour channels (R - G, R + G - 2B, R + G + B), each scaled to uint8."""
    r, g, b = (rgb[..., c].astype(np.float32) for c in range(3))
    o1 = (r - g + 255.0) / 2.0
    o2 = (r + g - 2.0 * b + 510.0) / 4.0
    o3 = (r + g + b) / 3.0
    return [np.clip(np.round(o), 0, 255).astype(np.uint8) for o in (o1, o2, o3)]


def _channels(rgb: np.ndarray, descriptor: str) -> list[np.ndarray]:
    """The grey image (where keypoints are found) first, then the channels to describe them on;
    for ``'gray'`` only the grey image, which serves for both."""
    gray = _gray(rgb)
    return [gray] if descriptor == "gray" else [gray] + _opponent(rgb)


def _detect_describe(channels: list[np.ndarray], mask: np.ndarray | None, sift) -> tuple[np.ndarray, np.ndarray]:
    """SIFT keypoints (K, 2) (x, y) found on ``channels[0]`` and described on each of the others
    (on ``channels[0]`` itself when it is alone): (K, 128) for one channel; for several (the
    opponent colours) one unit-length descriptor per channel at the same keypoints, concatenated
    (van de Sande et al., PAMI 2010)."""
    described = channels[1:] or channels[:1]
    kps = sift.detect(channels[0], mask)
    if not kps:
        return np.zeros((0, 2)), np.zeros((0, 128 * len(described)), np.float32)
    parts = []
    for channel in described:
        kept, d = sift.compute(channel, kps)
        if d is None or len(kept) != len(kps):  # SIFT describes every keypoint it found; say so if not
            raise RuntimeError("OpenCV SIFT dropped keypoints while describing them")
        parts.append(d / np.linalg.norm(d, axis=1, keepdims=True).clip(min=1e-6) if len(described) > 1 else d)
    xy = np.array([k.pt for k in kps], dtype=np.float64)
    return xy, np.concatenate(parts, 1).astype(np.float32)


# Texture features at one scale, by (texture digest, descriptor, mirrored, scale): they depend on
# nothing else, and a fit of one frame after another (or a benchmark worker) meets the same scales
# again. Each entry holds about a thousand descriptors (up to 1.5 MB at 384 floats).
_TEXTURE_FEATURES: OrderedDict[tuple, tuple[np.ndarray, np.ndarray]] = OrderedDict()
_MAX_TEXTURE_FEATURES = 24


def _texture_features(tex: np.ndarray, digest: str, flip: bool, scale: float, sift, descriptor: str) -> tuple[np.ndarray, np.ndarray]:
    """Keypoints (K, 2) of the texture (RGB uint8, mirrored left-right when ``flip``), found at
    ``scale`` and given in full-resolution pixels of the texture as it is, and their descriptors.

    Kept in memory (the last few) and on disk (:func:`sft.io.cache_dir`, ``texture-features``), by
    the texture's digest, the descriptor, the flip, the scale and OpenCV's version: a new process
    fitting the same cloth reads them instead of running SIFT over the texture again. A cache file
    that cannot be read is computed again; one that cannot be written is skipped."""
    key = (digest, descriptor, flip, round(scale, 6))
    if key in _TEXTURE_FEATURES:
        _TEXTURE_FEATURES.move_to_end(key)
        return _TEXTURE_FEATURES[key]
    folder = cache_dir("texture-features")
    path = None if folder is None else folder / (
        f"{digest}-{descriptor}-{int(flip)}-{key[3]:.6f}-opencv{cv2.__version__}-v{_FEATURES_VERSION}.npz")
    found = _read_features(path)
    if found is None:
        found = _compute_features(tex, flip, scale, sift, descriptor)
        _write_features(path, *found)
    xy, desc = found
    xy.setflags(write=False)
    desc.setflags(write=False)
    _TEXTURE_FEATURES[key] = (xy, desc)
    while len(_TEXTURE_FEATURES) > _MAX_TEXTURE_FEATURES:
        _TEXTURE_FEATURES.popitem(last=False)
    return xy, desc


_FEATURES_VERSION = 1  # raise when the features computed for a key change


def _compute_features(tex: np.ndarray, flip: bool, scale: float, sift, descriptor: str) -> tuple[np.ndarray, np.ndarray]:
    channels = _channels(np.ascontiguousarray(tex[:, ::-1]) if flip else tex, descriptor)
    small = [cv2.resize(c, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA) for c in channels] if scale < 1 else channels
    xy, desc = _detect_describe(small, None, sift)
    xy = (xy + 0.5) / (small[0].shape[1] / channels[0].shape[1]) - 0.5
    if flip:
        xy[:, 0] = tex.shape[1] - 1 - xy[:, 0]
    return xy, desc


def _read_features(path) -> tuple[np.ndarray, np.ndarray] | None:
    if path is None or not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            xy, desc = np.array(data["xy"]), np.array(data["desc"])
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
        return None  # torn or foreign: computed again (and rewritten)
    if xy.ndim != 2 or xy.shape[1:] != (2,) or desc.ndim != 2 or len(desc) != len(xy):
        return None
    return xy, desc


def _write_features(path, xy: np.ndarray, desc: np.ndarray) -> None:
    if path is None:
        return
    try:
        atomic_save_npz(path, xy=xy, desc=desc)
    except OSError:
        pass  # a read-only or full cache folder costs time, not the fit


def _ratio_matches(d_img, d_tex, uv_tex, ratio: float, distinct_uv: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Best texture match per image descriptor passing the ratio test against a distinct second best.

    ``d_img`` (N, D) and ``d_tex`` (M, D) descriptors, ``uv_tex`` (M, 2) the texture features' UV.
    A match (i, j) is kept when j is i's nearest texture descriptor, i is j's nearest image
    descriptor (mutual), and i's distance to j is below ``ratio`` times its distance to the
    nearest of its 8 nearest whose UV lies more than ``distinct_uv`` from j's (when one does).
    Returns the image indices (K,), texture indices (K,) and distances (K,).

    The candidates come from one (N, M) matrix of squared distances, |a|^2 + |b|^2 - 2 a.b (one
    BLAS product, read by the forward and the mutual search alike, where a brute-force matcher
    computes each pair twice); the distances that decide (each row's 8 nearest, each column's 2)
    are then computed again from the differences, as a brute-force matcher computes them, since
    the expansion loses the digits of small distances.
    """
    if len(d_img) == 0 or len(d_tex) < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
    a, b = np.asarray(d_img, np.float32), np.asarray(d_tex, np.float32)
    d2 = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * (a @ b.T)
    k = min(8, len(b))
    near = _nearest(d2, k)  # (N, k) candidate texture features of each image descriptor
    dist = _distances(a, b[near])
    order = dist.argsort(1, kind="stable")
    near, dist = np.take_along_axis(near, order, 1), np.take_along_axis(dist, order, 1)
    rows = np.arange(len(a))
    best = near[:, 0]
    back = _nearest(d2.T, min(2, len(a)))  # (M, 2) candidate image descriptors of each texture feature
    back_dist = _distances(b, a[back])
    nearest_image = np.take_along_axis(back, back_dist.argmin(1)[:, None], 1)[:, 0]  # ties: the lower index
    mutual = nearest_image[best] == rows
    elsewhere = np.linalg.norm(uv_tex[near[:, 1:]] - uv_tex[best][:, None], axis=-1) > distinct_uv  # (N, k - 1)
    has_second = elsewhere.any(1)
    second = dist[rows, 1 + elsewhere.argmax(1)]
    keep = mutual & (~has_second | (dist[:, 0] < ratio * second))
    return rows[keep], best[keep].astype(np.int64), dist[keep, 0]


def _distances(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(N, k) Euclidean distances of each x (N, D) to its k candidates y (N, k, D)."""
    diff = x[:, None, :] - y
    return np.sqrt(np.einsum("nkd,nkd->nk", diff, diff)).astype(np.float64)


def _nearest(d2: np.ndarray, k: int) -> np.ndarray:
    """(N, k) column indices of the k smallest entries of each row of ``d2`` (N, M), in increasing order."""
    if k >= d2.shape[1]:
        return np.broadcast_to(np.arange(d2.shape[1]), d2.shape).copy()
    # torch's top-k selection: several times faster here than NumPy's argpartition over the rows.
    near = torch.topk(torch.from_numpy(d2), k, dim=1, largest=False, sorted=False).indices
    return np.sort(near.numpy(), axis=1)  # by index: a stable sort then breaks ties by it


@dataclass(frozen=True)
class MatchSettings(Settings):
    """Settings of :func:`texture_matches`.

    Attributes:
        ratio: Lowe's ratio test threshold, in (0, 1].
        upscale: the observed image is enlarged this many times before detection (more keypoints
            on a small view of the cloth, at about the square of the factor in time).
        texture_scales: texture detection scales, relative to the cloth's apparent size.
        mirrored: also match the mirrored texture (the back of the cloth).
        distinct_uv: two texture features closer than this in UV count as one for the ratio test.
        stretch_tolerance: the inextensibility check allows this relative stretch plus two pixels' footprint.
        affine_tolerance_px: without depth, the residual allowed against the neighbours' affine map.
        descriptor: ``'opponent'`` (SIFT on the three opponent colour channels, 384 values) or
            ``'gray'`` (SIFT on the grey image, 128).
    """

    ratio: float = 0.8
    upscale: int = 3
    texture_scales: tuple[float, ...] = (0.7, 1.0, 1.5)
    mirrored: bool = True
    distinct_uv: float = 0.03
    stretch_tolerance: float = 0.05
    affine_tolerance_px: float = 2.0
    descriptor: str = "opponent"

    def _check(self) -> None:
        check_range("matching.ratio", self.ratio, 0.0, 1.0, lo_open=True)
        check_int("matching.upscale", self.upscale, minimum=1)
        scales = self.texture_scales
        if not (isinstance(scales, (tuple, list)) and scales
                and all(isinstance(x, (int, float)) and not isinstance(x, bool) and x > 0 for x in scales)):
            raise InputError(f"matching.texture_scales must be one or more positive scales, got {scales!r}")
        check_bool("matching.mirrored", self.mirrored)
        check_positive("matching.distinct_uv", self.distinct_uv, allow_zero=True)
        check_positive("matching.stretch_tolerance", self.stretch_tolerance, allow_zero=True)
        check_positive("matching.affine_tolerance_px", self.affine_tolerance_px)
        check_choice("matching.descriptor", self.descriptor, _DESCRIPTORS)


def texture_matches(obs: Observation, template: Template, settings: MatchSettings | None = None, **options) -> Matches:
    """SIFT matches between the template texture (and its mirror image) and the observed RGB.

    Args:
        settings: :class:`MatchSettings` (its defaults when None).
        **options: instead of ``settings``, any of its fields (``upscale=2``).

    Returns:
        :class:`Matches`; empty (with ``counts`` saying where they were lost) on a plain texture,
        and on a depth-only observation (``obs.has_rgb`` False: ``counts["colour"]`` is 0), where
        there is no colour image to find the texture in.

    Raises:
        InputError: settings out of range (see :class:`MatchSettings`), or both ``settings`` and options.
    """
    if not isinstance(obs, Observation):
        raise TypeError(f"obs must be an sft.Observation, got {type(obs).__name__}")
    if settings is not None and options:
        raise InputError(f"give texture_matches a MatchSettings or options, not both (got {sorted(options)})")
    if settings is None:
        settings = MatchSettings.from_dict(options)  # refuses an unknown option, naming the valid ones
    if not isinstance(settings, MatchSettings):
        raise InputError(f"settings must be a MatchSettings, got {type(settings).__name__}")
    s = settings
    ratio, upscale, texture_scales, mirrored = s.ratio, s.upscale, tuple(s.texture_scales), s.mirrored
    distinct_uv, stretch_tolerance, affine_tolerance_px, descriptor = (s.distinct_uv, s.stretch_tolerance,
                                                                       s.affine_tolerance_px, s.descriptor)
    if not obs.has_rgb:  # depth-only: no texture to see (SIFT on a black image finds nothing anyway)
        return _empty({"colour": 0, "image_keypoints": 0, "texture_keypoints": 0, "ratio_test": 0, "on_surface": 0,
                       "geometric": 0})
    sift = cv2.SIFT_create()
    rgb = rgb_to_uint8(obs.rgb)
    mask = obs.mask[0].cpu().numpy().astype(np.uint8) * 255
    counts = {"image_keypoints": 0, "texture_keypoints": 0, "ratio_test": 0, "on_surface": 0, "geometric": 0}
    if not mask.any():
        return _empty(counts)
    big = [cv2.resize(c, None, fx=upscale, fy=upscale, interpolation=cv2.INTER_CUBIC) for c in _channels(rgb, descriptor)]
    big_mask = cv2.resize(mask, None, fx=upscale, fy=upscale, interpolation=cv2.INTER_NEAREST)
    img_xy, d_img = _detect_describe(big, big_mask, sift)
    counts["image_keypoints"] = len(img_xy)
    if len(img_xy) == 0:
        return _empty(counts)
    img_xy = (img_xy + 0.5) / upscale - 0.5

    tex = template.texture.numpy()
    th, tw = tex.shape[:2]
    # The texture at the cloth's apparent size: mask area (upscaled) against the texture's area.
    # Rounded to an eighth of an octave, so that the texture's features at these scales can be reused.
    base = float(np.sqrt(mask.astype(bool).sum() * upscale**2 / (th * tw)))
    base = min(1.0, 2.0 ** (round(8.0 * np.log2(base)) / 8.0))
    scales = sorted({min(1.0, base * s) for s in texture_scales})
    digest = hashlib.blake2b(tex.tobytes(), digest_size=16).hexdigest()
    candidates = []  # (image index, texture uv, mirrored, descriptor distance)
    for flip in ((False, True) if mirrored else (False,)):
        found = [_texture_features(tex, digest, flip, s, sift, descriptor) for s in scales]
        tex_xy = np.concatenate([xy for xy, _ in found])
        d_tex = np.concatenate([d for _, d in found])
        counts["texture_keypoints"] += len(tex_xy)
        if len(tex_xy) == 0:
            continue
        uv = np.stack([(tex_xy[:, 0] + 0.5) / tw, 1.0 - (tex_xy[:, 1] + 0.5) / th], 1)
        qi, ti, dist = _ratio_matches(d_img, d_tex, uv, ratio, distinct_uv)
        candidates += [(q, uv[t], flip, d) for q, t, d in zip(qi, ti, dist)]
    # One match per image keypoint and per pixel: the closest descriptor wins.
    best: dict[tuple[int, int], tuple] = {}
    for cand in sorted(candidates, key=lambda c: c[3]):
        key = tuple(np.round(img_xy[cand[0]] * 2).astype(int))
        best.setdefault(key, cand)
    counts["ratio_test"] = len(best)
    if not best:
        return _empty(counts)
    chosen = list(best.values())
    pixels = img_xy[[c[0] for c in chosen]]
    uv = np.array([c[1] for c in chosen])
    flips = np.array([c[2] for c in chosen], bool)
    face, bary = uv_to_surface(template, uv)
    on = face >= 0
    counts["on_surface"] = int(on.sum())
    matches = Matches(pixels[on], face[on], bary[on], _depth_points(obs, pixels[on]), flips[on], counts)
    keep = _geometric_check(matches, template, obs, stretch_tolerance, affine_tolerance_px)
    matches = matches.subset(keep)
    counts["geometric"] = len(matches)
    return Matches(matches.pixels, matches.faces, matches.bary, matches.points, matches.mirrored, counts)


def _depth_points(obs: Observation, pixels: np.ndarray) -> np.ndarray:
    """(M, 3) world points at the pixels (nearest pixel's depth); NaN where the depth is invalid."""
    depth = obs.depth[0].cpu().double()
    h, w = depth.shape
    ij = np.clip(np.round(pixels).astype(np.int64), 0, [w - 1, h - 1])
    z = depth[ij[:, 1], ij[:, 0]]
    z = torch.where(z > 0, z, torch.full_like(z, float("nan")))
    cam = obs.camera.to(dtype=torch.float64)
    pts = cam.unproject(torch.from_numpy(pixels)[None], z[None])[0]
    return pts.numpy()


def _geometric_check(matches: Matches, template: Template, obs: Observation, stretch_tol: float, affine_tol: float) -> np.ndarray:
    """Boolean keep-mask over the matches."""
    n = len(matches)
    keep = np.ones(n, bool)
    if n < 2:
        return keep
    rest = matches.surface_points(template.verts, template.faces)
    has = matches.has_depth
    if has.sum() >= 2:
        # Inextensibility: |P_i - P_j| <= (1 + tol) |rest_i - rest_j| + slack. Drop the worst offender
        # until no pair violates it.
        idx = np.nonzero(has)[0]
        p = matches.points[idx]
        cam = obs.camera.to(dtype=torch.float64)
        dist_cam = np.linalg.norm(p - cam.center[0].numpy(), axis=1)
        px_size = dist_cam / float(cam.intrinsics[0, 0, 0])
        slack = 2.0 * (px_size[:, None] + px_size[None, :])
        d_obs = np.linalg.norm(p[:, None] - p[None], axis=-1)
        d_rest = np.linalg.norm(rest[idx][:, None] - rest[idx][None], axis=-1)
        bad = d_obs > (1.0 + stretch_tol) * d_rest + slack
        alive = np.ones(len(idx), bool)
        while True:
            counts = (bad & alive[None] & alive[:, None]).sum(1)
            worst = int(np.argmax(counts))
            if counts[worst] == 0:
                break
            alive[worst] = False
        keep[idx[~alive]] = False
    # Without depth: a match must agree with the affine map (template -> image) of its neighbours.
    idx = np.nonzero(keep & ~has)[0]
    if len(idx) >= 8:
        keep[idx[~_affine_consistent(rest[idx], matches.pixels[idx], affine_tol)]] = False
    return keep


def _affine_consistent(rest: np.ndarray, pixels: np.ndarray, tol_px: float, k: int = 6) -> np.ndarray:
    """Leave-one-out: residual of each match against the affine fit to its k nearest (in the template)."""
    from scipy.spatial import cKDTree

    tree = cKDTree(rest)
    _, nn = tree.query(rest, k=k + 1)
    ok = np.ones(len(rest), bool)
    for i, row in enumerate(nn):
        nb = row[1:]
        a = np.concatenate([rest[nb], np.ones((len(nb), 1))], 1)
        sol, *_ = np.linalg.lstsq(a, pixels[nb], rcond=None)
        pred = np.append(rest[i], 1.0) @ sol
        resid = np.linalg.norm(pred - pixels[i])
        # Scale the tolerance with the neighbourhood's spread: far neighbours predict loosely.
        spread = np.linalg.norm(pixels[nb] - pixels[nb].mean(0), axis=1).mean()
        ok[i] = resid < tol_px + 0.25 * spread
    return ok
