"""Dense correspondences by render and compare: optical flow from the estimate's image to the observed one.

The texture matches (:func:`sft.classical.matching.texture_matches`) are few on a 128 x 128 image (5
to 25 on the `folds` test images) because each must be found in the whole texture. Once the
estimate is near, the search is local: render the estimate exactly, with its texture, and the
optical flow from that image to the observed one says where each rendered surface point was seen.
Flow is run both ways and a pixel kept only where the two agree (forward-backward check), which
drops the parts that the estimate shows but the camera does not (another layer on top, or the
background).
"""

from __future__ import annotations

import weakref
from typing import TYPE_CHECKING

import cv2
import numpy as np
import torch

from sft.geometry.correspondences import Matches
from sft.observation import Observation
from sft.template import Template
from sft.texture import rgb_to_uint8

if TYPE_CHECKING:
    from sft.render.raycast import Hits

__all__ = ["flow_matches"]

_PRESETS = {"ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST, "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
            "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM}


def flow_matches(obs: Observation, template: Template, verts: torch.Tensor, *, max_matches: int = 400,
                 consistency_px: float = 1.0, preset: str = "fast", seed: int = 0, hits: Hits | None = None) -> Matches:
    """Correspondences between points of the estimate's surface and observed 3D points.

    Args:
        verts: (V, 3) the estimate.
        max_matches: at most this many (a seeded random subset of the consistent pixels).
        consistency_px: largest forward-backward flow disagreement kept, in pixels.
        preset: OpenCV DIS optical flow preset {'ultrafast', 'fast', 'medium'}.
        hits: the estimate's ray hits (:func:`sft.render.raycast.raycast_hits` of ``verts`` and
            the observation's camera), when the caller has them: the estimate's image is then
            shaded from them in NumPy (:func:`sft.render.raycast.grey_image`), not rendered anew.

    Returns:
        :class:`~sft.geometry.correspondences.Matches`: for each kept pixel of the estimate's render, its
        face and barycentric coordinates on the estimate, and the observed point where the flow
        lands (nearest pixel's depth); only pixels landing inside the mask with valid depth.
    """
    from sft.render.raycast import camera_rays, grey_image, render_template

    if preset not in _PRESETS:
        raise ValueError(f"preset must be one of {sorted(_PRESETS)}, got {preset!r}")
    if max_matches < 1 or consistency_px <= 0:
        raise ValueError(f"max_matches must be >= 1 and consistency_px > 0, got {max_matches}, {consistency_px}")
    verts = torch.as_tensor(verts).detach().cpu().float()
    if verts.shape != template.verts.shape:
        raise ValueError(f"verts must have shape {tuple(template.verts.shape)}, got {tuple(verts.shape)}")
    if hits is None:
        render = render_template(template, obs.camera.to(dtype=torch.float32), verts)
        ours = _grey(render.rgb[0])
        drawn, face_ids, bary_img = render.mask[0, 0].numpy(), render.face_ids[0, 0].numpy(), render.bary[0].numpy()
    else:
        ours = grey_image(template, obs.camera, verts, hits)
        drawn, face_ids, bary_img = hits.mask, hits.face_ids, hits.bary.transpose(2, 0, 1)
    theirs = _observed_grey(obs)
    dis = cv2.DISOpticalFlow_create(_PRESETS[preset])
    forward, backward = dis.calc(ours, theirs, None), dis.calc(theirs, ours, None)

    h, w = ours.shape
    ys, xs = np.nonzero(drawn)
    tx, ty = xs + forward[ys, xs, 0], ys + forward[ys, xs, 1]
    ti, tj = np.round(ty).astype(np.int64), np.round(tx).astype(np.int64)
    keep = (ti >= 0) & (ti < h) & (tj >= 0) & (tj < w)
    ys, xs, tx, ty, ti, tj = (a[keep] for a in (ys, xs, tx, ty, ti, tj))
    disagreement = np.hypot(tx + backward[ti, tj, 0] - xs, ty + backward[ti, tj, 1] - ys)
    depth = obs.depth[0].cpu().numpy()
    keep = (disagreement < consistency_px) & obs.mask[0].cpu().numpy()[ti, tj] & (depth[ti, tj] > 0)
    ys, xs, tx, ty, ti, tj = (a[keep] for a in (ys, xs, tx, ty, ti, tj))
    if len(ys) > max_matches:
        pick = np.sort(np.random.default_rng(seed).choice(len(ys), max_matches, replace=False))
        ys, xs, tx, ty, ti, tj = (a[pick] for a in (ys, xs, tx, ty, ti, tj))

    faces = face_ids[ys, xs]
    bary = bary_img[:, ys, xs].T.astype(np.float64)
    # the landing pixels back-projected with their depth: K^-1 [x, y, 1] z (the camera's cached rays), then to the world
    c2w = obs.camera.camera_to_world[0].detach().cpu().double().numpy()
    _, rays, _ = camera_rays(obs.camera, 0)
    points = (rays[ti * w + tj] * depth[ti, tj].astype(np.float64)[:, None]) @ c2w[:3, :3].T + c2w[:3, 3]
    return Matches(np.stack([tx, ty], 1), faces.astype(np.int64), bary, points, np.zeros(len(ys), bool),
                   {"rendered": int(drawn.sum()), "consistent": int(keep.sum()), "kept": len(ys)})


# Each observation's grey image, by observation object (an Observation is frozen): a tracked
# frame's refinement finds flow from it several times.
_OBSERVED: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _observed_grey(obs: Observation) -> np.ndarray:
    grey = _OBSERVED.get(obs)
    if grey is None:
        grey = _OBSERVED[obs] = _grey(obs.rgb)
        grey.setflags(write=False)
    return grey


def _grey(rgb: torch.Tensor) -> np.ndarray:
    """(3, H, W) float image in [0, 1] -> (H, W) uint8 luminance."""
    return cv2.cvtColor(rgb_to_uint8(rgb), cv2.COLOR_RGB2GRAY)
