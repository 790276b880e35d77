"""Procedural cloth textures and texture lookup at UV coordinates.

UV convention (the OBJ / OpenGL one): ``u`` runs left to right across the image, ``v`` runs bottom to
top, so image row 0 is ``v = 1``. Getting this wrong mirrors the texture, after which feature matching
against the template finds almost nothing; every renderer in ``sft`` samples through
:func:`sample_texture` so that they all agree.
"""

from __future__ import annotations

from sft.errors import InputError

import cv2
import numpy as np
import torch
import torch.nn.functional as F

__all__ = ["TEXTURE_KINDS", "make_texture", "sample_texture", "rgb_to_uint8"]

TEXTURE_KINDS = ("textured", "plain", "patterned")

_PLAIN_RGB = (170, 190, 215)  # a light blue-grey towel


def make_texture(kind: str = "textured", *, width: int = 512, height: int = 768, seed: int = 0,
                 colour: tuple[int, int, int] | None = None) -> np.ndarray:
    """Make a cloth texture image.

    Args:
        kind: {'textured', 'plain', 'patterned'}. ``'textured'`` is a feature-rich, asymmetric
            pattern (so that keypoint matching works and a mirrored or rotated copy is
            distinguishable); ``'plain'`` is one colour, on which matching-based methods must fail
            gracefully; ``'patterned'`` is what real towels have: one base colour with stripes,
            checks, a border or corner patches (drawn from ``seed``), often symmetric.
        width, height: image size in pixels.
        seed: seed of the pattern; the same seed gives the same bytes.
        colour: RGB of a ``'plain'`` texture (default: a light blue-grey); ignored otherwise.

    Returns:
        uint8 array of shape (height, width, 3), RGB.
    """
    if kind not in TEXTURE_KINDS:
        raise InputError(f"texture kind must be one of {TEXTURE_KINDS}, got {kind!r}")
    if width < 8 or height < 8:
        raise InputError(f"texture must be at least 8 x 8 pixels, got {width} x {height}")
    if kind == "plain":
        rgb = _PLAIN_RGB if colour is None else tuple(int(c) for c in colour)
        if len(rgb) != 3 or not all(0 <= c <= 255 for c in rgb):
            raise InputError(f"colour must be three integers in [0, 255], got {colour!r}")
        return np.broadcast_to(np.array(rgb, np.uint8), (height, width, 3)).copy()
    if kind == "patterned":
        return _patterned(width, height, seed)

    rng = np.random.default_rng(seed)
    # Smooth colour field as the base, so every region has its own hue (helps the ratio test).
    base = rng.uniform(60, 200, size=(max(2, height // 96), max(2, width // 96), 3)).astype(np.float32)
    img = cv2.resize(base, (width, height), interpolation=cv2.INTER_CUBIC)
    scale = min(width, height)
    for _ in range(int(0.0009 * width * height) + 40):
        colour = tuple(int(c) for c in rng.integers(0, 256, 3))
        shape = rng.integers(0, 4)
        x, y = int(rng.integers(0, width)), int(rng.integers(0, height))
        size = int(rng.uniform(0.01, 0.06) * scale) + 2
        if shape == 0:
            cv2.circle(img, (x, y), size, colour, thickness=int(rng.choice([-1, 2, 3])), lineType=cv2.LINE_AA)
        elif shape == 1:
            dx, dy = int(rng.uniform(0.5, 2.0) * size), int(rng.uniform(0.5, 2.0) * size)
            cv2.rectangle(img, (x, y), (x + dx, y + dy), colour, thickness=int(rng.choice([-1, 2])))
        elif shape == 2:
            pts = np.stack([x + rng.normal(0, 2 * size, 4), y + rng.normal(0, 2 * size, 4)], 1).astype(np.int32)
            cv2.polylines(img, [pts], isClosed=False, color=colour, thickness=2, lineType=cv2.LINE_AA)
        else:
            tri = np.stack([x + rng.normal(0, size, 3), y + rng.normal(0, size, 3)], 1).astype(np.int32)
            cv2.fillConvexPoly(img, tri, colour, lineType=cv2.LINE_AA)
    # Fine grain, like woven cloth; keeps SIFT busy at small scales too.
    img += rng.normal(0.0, 6.0, size=img.shape).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)


def _patterned(width: int, height: int, seed: int) -> np.ndarray:
    """A towel-like pattern: a base colour and one or two of stripes, checks, a border, corner patches."""
    rng = np.random.default_rng(seed)
    base = rng.integers(40, 230, 3)
    img = np.broadcast_to(base.astype(np.float32), (height, width, 3)).copy()
    scale = min(width, height)

    def colour() -> tuple[int, ...]:
        return tuple(int(c) for c in rng.integers(0, 256, 3))

    kinds = rng.choice(["stripes", "checks", "border", "corners"], size=int(rng.integers(1, 3)), replace=False)
    for kind in kinds:
        if kind == "stripes":
            period = int(rng.uniform(0.08, 0.3) * scale) + 2
            band = max(1, int(rng.uniform(0.2, 0.6) * period))
            c = colour()
            horizontal = bool(rng.integers(0, 2))
            for start in range(int(rng.integers(0, period)), height if horizontal else width, period):
                if horizontal:
                    img[start:start + band, :] = c
                else:
                    img[:, start:start + band] = c
        elif kind == "checks":
            cell = int(rng.uniform(0.06, 0.25) * scale) + 2
            c = np.array(colour(), np.float32)
            yy, xx = np.mgrid[0:height, 0:width]
            img[((yy // cell) + (xx // cell)) % 2 == 1] = c
        elif kind == "border":
            inset = int(rng.uniform(0.0, 0.08) * scale)
            thick = max(2, int(rng.uniform(0.02, 0.08) * scale))
            cv2.rectangle(img, (inset, inset), (width - 1 - inset, height - 1 - inset), colour(), thickness=thick)
        else:  # patches in some corners (one corner only: no symmetry left)
            size = int(rng.uniform(0.1, 0.25) * scale) + 2
            c = colour()
            corners = [(0, 0), (width - size, 0), (0, height - size), (width - size, height - size)]
            for k in rng.choice(4, size=int(rng.integers(1, 5)), replace=False):
                x, y = corners[k]
                img[y:y + size, x:x + size] = c
    # A faint weave: real cloth is never one flat colour.
    img += rng.normal(0.0, 2.0, size=img.shape).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)


def sample_texture(texture: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Bilinearly sample a texture at UV coordinates (differentiable in both).

    Args:
        texture: (B, C, Ht, Wt) float texture, or (C, Ht, Wt) shared by the batch.
        uv: (B, N, 2) coordinates in [0, 1]; ``v`` points up (row 0 of the image is ``v = 1``).
            Values outside [0, 1] clamp to the border.

    Returns:
        (B, N, C) sampled values.
    """
    if uv.ndim != 3 or uv.shape[-1] != 2:
        raise ValueError(f"uv must have shape (B, N, 2), got {tuple(uv.shape)}")
    if texture.ndim == 3:
        texture = texture.unsqueeze(0).expand(uv.shape[0], -1, -1, -1)
    if texture.ndim != 4 or texture.shape[0] != uv.shape[0]:
        raise ValueError(
            f"texture must have shape (C, Ht, Wt) or (B, C, Ht, Wt) with B = {uv.shape[0]}, got {tuple(texture.shape)}"
        )
    # align_corners=False maps [-1, 1] to the outer edges of the border texels, which is the
    # usual OBJ meaning of u in [0, 1]; the v axis is flipped because image rows grow downwards.
    grid = torch.stack([2.0 * uv[..., 0] - 1.0, 1.0 - 2.0 * uv[..., 1]], dim=-1).unsqueeze(1)
    out = F.grid_sample(texture.to(uv.dtype), grid, mode="bilinear", padding_mode="border", align_corners=False)
    return out.squeeze(2).transpose(1, 2)


def rgb_to_uint8(rgb: torch.Tensor) -> np.ndarray:
    """(3, H, W) float image in [0, 1] -> (H, W, 3) uint8 array, rounded to the nearest level.

    The one conversion every OpenCV consumer (texture matching, optical flow, the saved PNG) uses,
    so that they see the same bytes; values outside [0, 1] are clipped.
    """
    if not isinstance(rgb, torch.Tensor) or rgb.ndim != 3 or rgb.shape[0] != 3:
        shape = tuple(rgb.shape) if isinstance(rgb, torch.Tensor) else type(rgb).__name__
        raise ValueError(f"rgb must be a (3, H, W) tensor, got {shape}")
    return (rgb.detach().cpu().float().clamp(0, 1) * 255.0).round().to(torch.uint8).permute(1, 2, 0).numpy()
