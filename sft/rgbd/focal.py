"""Checking the focal length against the template's metric texture.

A focal length off by a couple of degrees of field of view (intrinsics from another unit of the same
camera model, a zoom setting, a resized image) stretches the back-projected depth sideways: lateral
coordinates ``x = (u - c_x) z / f`` scale by ``f_true / f_given`` while depth does not. The cloth is
inextensible and its size is known, so the texture gives a ruler: two SIFT-matched texture points
(:func:`sft.classical.matching.texture_matches`) a short way apart on the template must be that far
apart in space, up to bending. The lateral scale that best restores those distances estimates the
focal length's error.

Short pairs are used (bending shortens the chord of a longer one), with a truncated quadratic cost
so that a wrong match or a pair across a fold does not pull the estimate. On the first 20 `paper`
test samples through the simulated sensor (`benchmarks/rgbd_robustness.py`'s frames) the estimate
was within 1.7% (RMS 0.5%) of the truth, both with the true focal length and with one 2 degrees of
field of view off (a 4.6% error).
"""

from __future__ import annotations

import numpy as np
import torch

from sft.observation import Observation
from sft.template import Template

__all__ = ["estimate_focal_scale"]


def estimate_focal_scale(
    obs: Observation,
    template: Template,
    *,
    matches=None,
    search: tuple[float, float] = (0.85, 1.15),
    pair_range: tuple[float, float] = (0.075, 0.6),
    truncation: float = 0.0125,
    min_pairs: int = 100,
) -> dict:
    """How much to scale the observation's focal length so that the texture's distances come out right.

    Args:
        obs: an observation with depth, in template units (:func:`sft.rgbd.prepare.prepare_rgbd`'s).
        matches: texture matches of ``obs`` (:func:`sft.classical.matching.texture_matches`), made if
            not given.
        search: the range of scales tried (in steps of 0.1%).
        pair_range: match pairs whose template distance lies in this range, as fractions of the
            template's shorter side.
        truncation: residuals are capped at this fraction of the shorter side.
        min_pairs: fewer usable pairs than this: no estimate.

    Returns:
        ``{"scale": s or None, "matches": m, "pairs": p}``: multiply ``fx`` and ``fy`` by ``s``.
        ``scale`` is None when the texture gave too few matches (a plain cloth).
    """
    from sft.classical.matching import texture_matches

    if not isinstance(obs, Observation):
        raise TypeError(f"obs must be an sft.Observation, got {type(obs).__name__}")
    lo, hi = search
    if not 0 < lo < 1 < hi:
        raise ValueError(f"search must be (low, high) with 0 < low < 1 < high, got {search}")
    m = texture_matches(obs, template) if matches is None else matches
    ok = m.has_depth
    out = {"scale": None, "matches": int(ok.sum()), "pairs": 0}
    if ok.sum() < 3:
        return out
    # camera frame: lateral = x, y
    pts = obs.camera.to("cpu").world_to_camera_points(torch.from_numpy(m.points[ok])[None])[0].numpy()
    rest = m.surface_points(template.verts, template.faces)[ok]
    i, j = np.triu_indices(len(pts), 1)
    side = float(template.shorter_side)
    d = np.linalg.norm(rest[i] - rest[j], axis=1)
    use = (d > pair_range[0] * side) & (d < pair_range[1] * side)
    out["pairs"] = int(use.sum())
    if use.sum() < min_pairs:
        return out
    diff, d = pts[i[use]] - pts[j[use]], d[use]
    lateral, axial = np.square(diff[:, :2]).sum(1), np.square(diff[:, 2])
    scales = np.arange(round(lo * 1000), round(hi * 1000) + 1) / 1000.0
    cap = (truncation * side) ** 2
    # (S, P) residuals of every scale tried: chord length with the lateral part divided by s.
    chords = np.sqrt(lateral[None] / np.square(scales)[:, None] + axial[None])
    cost = np.minimum(np.square(chords - d[None]), cap).sum(1)
    out["scale"] = float(scales[int(np.argmin(cost))])
    return out
