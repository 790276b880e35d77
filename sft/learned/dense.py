"""Dense correspondences: a network that says, for every pixel of the cloth, which point of the
template is seen there.

Where the texture matches (:func:`sft.classical.matching.texture_matches`) find a few points of a
textured cloth, this finds hundreds on any grid cloth, plain or textured, with or without colour,
crumpled or flat: it learns from the cloth's shape in the depth and normals (the folds, the edges,
the corners) where each part of the cloth went.

- **Input**: the family DeformNet's crop (:func:`sft.learned.general.crop_inputs`: colour, relative
  depth, mask and normals about the observed mask, ``image_size`` square), the pixel coordinates,
  and two constant channels: ``log`` of the cloth's aspect and the crop's width in shorter sides.
- **Output**, at ``output_size`` square over the same crop: per pixel, the rest position
  ``p = (x, y) / s`` of the surface point seen there (about the cloth's centre, in shorter sides
  ``s``) and the log of the error the network expects of it.
- **Up to the cloth's symmetries.** Nothing in a plain cloth's image says which corner is which;
  the loss is the minimum over the rectangle's symmetries (4, or 8 for a square) acting on ``p``, so
  the network learns one labelling per image.
- :func:`dense_matches` turns a prediction into :class:`~sft.geometry.correspondences.Matches` (the
  pixel, the template face and barycentrics, the observed 3D point), the form every estimate here
  takes correspondences in.
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from sft.camera import Camera
from sft.errors import InputError
from sft.geometry.correspondences import Matches
from sft.learned.general import _crop_box, check_grid_template, crop_inputs, crop_width
from sft.learned.model import pixel_coords
from sft.observation import Observation
from sft.settings import Settings, check_bool, check_int, check_positive
from sft.template import Template

__all__ = ["DEFAULT_DENSE_CHECKPOINT", "DEFAULT_DENSE_TEMPLATE_CHECKPOINT", "DenseSettings", "dense_model_for",
           "default_dense_model", "texture_symmetries", "template_key", "DenseNetConfig", "DenseCorrespondenceNet", "dense_inputs", "crop_camera", "rest_coordinates",
           "plane_symmetries", "rest_to_uv", "dense_targets", "symmetric_dense_loss", "mirror_inputs", "mirror_average", "output_mask", "predict_dense", "dense_matches",
           "DENSE_FORMAT", "dense_state", "load_dense_model", "export_dense_weights", "INPUT_CHANNELS"]

INPUT_CHANNELS = 8 + 2 + 2  # crop channels, pixel coordinates, log aspect and crop width
DENSE_FORMAT = "sft-dense-correspondences"
_NEEDS = "the dense-correspondence network"
#: The shipped weights (any flat grid cloth of the family they were trained on).
DEFAULT_DENSE_CHECKPOINT = Path(__file__).parent / "weights" / "dense.pt"
#: Weights fine-tuned for the report's 4 x 6 textured cloth (they know its texture, so its labelling);
#: used for that template when present, before :data:`DEFAULT_DENSE_CHECKPOINT`.
DEFAULT_DENSE_TEMPLATE_CHECKPOINT = Path(__file__).parent / "weights" / "dense-4x6.pt"


@dataclass(frozen=True)
class DenseSettings(Settings):
    """Attributes: ``checkpoint``, the weights' file (None: the shipped ones); ``count``, the most
    correspondences kept; ``max_error``, the largest expected error (shorter sides) a pixel may
    have to be kept; ``mirror``, whether the prediction is averaged with the mirror image's
    (:func:`dense_matches`, :func:`predict_dense`)."""

    checkpoint: str | None = None
    count: int = 400
    max_error: float = 0.25
    mirror: bool = False

    def _check(self) -> None:
        if self.checkpoint is not None and not isinstance(self.checkpoint, (str, os.PathLike)):
            raise InputError(f"dense.checkpoint must be a file path or null, got {self.checkpoint!r}")
        check_int("dense.count", self.count, minimum=1)
        check_positive("dense.max_error", self.max_error)
        check_bool("dense.mirror", self.mirror)


@dataclass
class DenseNetConfig:
    """Everything needed to rebuild a :class:`DenseCorrespondenceNet` (plain types; stored in checkpoints).

    ``widths``: the channels at the four scales below the input (``image_size / 2`` down to
    ``image_size / 16``); ``output_size`` must be ``image_size / 2``. ``family``: the
    :class:`~sft.family.ClothFamily` the weights were trained on (as a dict). ``template``: for
    weights fine-tuned on one cloth, its :func:`template_key` (they then know its texture, and so
    its labelling, and are refused for another cloth); empty for a family model.
    """

    image_size: int = 128
    output_size: int = 64
    widths: tuple = (32, 48, 64, 96)
    crop_margin: float = 0.1
    family: dict = field(default_factory=dict)
    template: dict = field(default_factory=dict)
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.widths = tuple(self.widths)
        for name in ("image_size", "output_size"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 16:
                raise InputError(f"{name} must be an integer >= 16, got {value!r}")
        if self.image_size % 16 or self.output_size * 2 != self.image_size:
            raise InputError(f"image_size must be a multiple of 16 and output_size half of it, got "
                             f"{self.image_size} and {self.output_size}")
        if len(self.widths) != 4 or not all(isinstance(w, int) and not isinstance(w, bool) and w >= 4 for w in self.widths):
            raise InputError(f"widths must be four integers >= 4, got {self.widths!r}")
        if isinstance(self.crop_margin, bool) or not isinstance(self.crop_margin, (int, float)) or not 0 <= self.crop_margin < 1:
            raise InputError(f"crop_margin must be a number in [0, 1), got {self.crop_margin!r}")
        if not isinstance(self.family, dict) or not isinstance(self.template, dict) or not isinstance(self.extra, dict):
            raise InputError("family, template and extra must be JSON objects")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["widths"] = list(self.widths)
        return d


def _block(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    groups = math.gcd(8, cout)
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1), nn.GroupNorm(groups, cout), nn.ReLU(inplace=True),
                         nn.Conv2d(cout, cout, 3, 1, 1), nn.GroupNorm(groups, cout), nn.ReLU(inplace=True))


class DenseCorrespondenceNet(nn.Module):
    """A small U-Net: (B, 12, S, S) crop channels -> (B, 3, S/2, S/2): the rest position ``p`` (2)
    in shorter sides and the log of its expected error (1)."""

    def __init__(self, config: DenseNetConfig):
        super().__init__()
        self.config = c = config
        w0, w1, w2, w3 = c.widths
        self.down = nn.ModuleList([_block(INPUT_CHANNELS, w0, 2), _block(w0, w1, 2), _block(w1, w2, 2), _block(w2, w3, 2)])
        self.up = nn.ModuleList([_block(w3 + w2, w2), _block(w2 + w1, w1), _block(w1 + w0, w0)])
        self.head = nn.Conv2d(w0, 3, 1)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """images: (B, 10, S, S) (the crop's 8 channels, log aspect and crop width; the pixel
        coordinates are added here). Returns (B, 3, S/2, S/2)."""
        x = torch.cat([images[:, :8], pixel_coords(images), images[:, 8:]], 1)
        skips = []
        for layer in self.down:
            x = layer(x)
            skips.append(x)
        for layer, skip in zip(self.up, reversed(skips[:-1])):
            x = nn.functional.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
            x = layer(torch.cat([x, skip], 1))
        return self.head(x)


def dense_inputs(obs: Observation, template: Template, config: DenseNetConfig) -> tuple[torch.Tensor, tuple[float, float, float]]:
    """The network's input for one observation: ((10, S, S) float32, the crop box (cx, cy, side) in pixels).

    Raises:
        InputError: the template is not a flat grid, or the observation's mask is empty.
    """
    check_grid_template(template, _NEEDS)
    has_rgb = bool(getattr(obs, "has_rgb", True))
    images, side = crop_inputs(obs, template.shorter_side, size=config.image_size, margin=config.crop_margin, has_rgb=has_rgb)
    cx, cy, _ = _crop_box(obs.mask[0].cpu(), config.crop_margin)
    w, h = template.size
    const = torch.tensor([math.log(max(w, h) / min(w, h)), crop_width(obs, template, side)], dtype=torch.float32)
    size = config.image_size
    return torch.cat([images, const[:, None, None].expand(2, size, size)], 0), (cx, cy, side)


def crop_camera(camera: Camera, box: tuple[float, float, float], size: int) -> Camera:
    """The camera whose ``size`` x ``size`` image is the square ``box`` (cx, cy, side) of ``camera``'s.

    Pixel ``(u, v)`` of the crop (centres at integers, as the full image's) sees what the full image
    sees at ``x = cx - side / 2 + (u + 0.5) side / size - 0.5`` (and likewise ``y``).
    """
    cx, cy, side = box
    r = size / side
    k = camera.intrinsics[:1].clone()
    x0, y0 = cx - 0.5 * side, cy - 0.5 * side
    k[:, 0, 0] = k[:, 0, 0] * r
    k[:, 1, 1] = k[:, 1, 1] * r
    k[:, 0, 1] = k[:, 0, 1] * r
    k[:, 0, 2] = (k[:, 0, 2] + 0.5 - x0) * r - 0.5
    k[:, 1, 2] = (k[:, 1, 2] + 0.5 - y0) * r - 0.5
    return Camera(k, camera.world_to_camera[:1], width=size, height=size)


def rest_coordinates(template: Template) -> torch.Tensor:
    """(V, 2) float64 rest positions ``p = (x, y) / s`` about the flat grid's centre, in shorter sides."""
    xy = template.verts[:, :2].double()
    centre = 0.5 * (xy.amin(0) + xy.amax(0))
    return (xy - centre) / template.shorter_side


def plane_symmetries(template: Template, *, dtype=torch.float32) -> torch.Tensor:
    """(S, 2, 2) the maps of the rest plane onto itself that keep the rectangle (the identity, the
    half turn and the two mirrors; on a square also the quarter turns and the diagonal mirrors),
    whatever the texture: :meth:`~sft.template.Template.symmetry_maps` of the cloth made plain.
    They act on :func:`rest_coordinates`."""
    return template.with_texture("plain").symmetry_maps().to(dtype)


def texture_symmetries(template: Template, *, dtype=torch.float32) -> torch.Tensor:
    """(S, 2, 2) the maps of :func:`plane_symmetries` that the template's texture does not break
    (:meth:`~sft.template.Template.symmetry_maps`): the identity alone for an asymmetric texture,
    all of them for a plain cloth."""
    return template.symmetry_maps().to(dtype)


def template_key(template: Template) -> dict:
    """What a model fine-tuned on one cloth depends on: its grid (as
    :func:`sft.learned.checkpoint.template_signature`) and a hash of its texture."""
    import hashlib

    from sft.learned.checkpoint import template_signature

    tex = np.asarray(template.texture)
    tex = np.round(np.clip(tex, 0, 1) * 255).astype(np.uint8) if tex.dtype != np.uint8 else tex
    return {**template_signature(template), "texture_sha1": hashlib.sha1(np.ascontiguousarray(tex).tobytes()).hexdigest()}


def dense_targets(verts: torch.Tensor, template: Template, camera: Camera, box: tuple[float, float, float], size: int
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """The true rest position seen at each pixel of the crop: ((2, size, size) float32 ``p``, (size, size) bool hit).

    ``verts``: (V, 3) the true world vertices; the crop is rendered exactly (ray casting) through
    :func:`crop_camera`.
    """
    from sft.render.raycast import raycast

    r = raycast(verts.float(), template.faces, crop_camera(camera, box, size), shade=False)
    hit = r.mask[0, 0]
    fid = r.face_ids[0, 0].clamp(min=0)
    corners = template.faces[fid]  # (size, size, 3)
    p = rest_coordinates(template).float()[corners]  # (size, size, 3, 2)
    target = (r.bary[0].permute(1, 2, 0)[..., None] * p).sum(-2)
    return (target * hit[..., None]).permute(2, 0, 1).contiguous(), hit


def symmetric_dense_loss(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor, maps: torch.Tensor
                         ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The minimum over the plane's symmetries of the mean position error, plus the error head's loss.

    Args:
        pred: (B, 3, H, W) the network's output (``p`` and the log expected error).
        target: (B, 2, H, W) true ``p``.
        valid: (B, H, W) bool, the pixels with a target.
        maps: (B, S, 2, 2) each sample's symmetries (padded by repeating the identity).

    Returns:
        ``(position loss (B,), error-head loss (B,), chosen map (B,))``: the position loss is the
        mean over valid pixels of ``||p - A p*||`` for the best ``A``; the error head is fitted (L1)
        to the log of that error, which it does not move.
    """
    p, log_err = pred[:, :2], pred[:, 2]
    mapped = torch.einsum("bsij,bjhw->bsihw", maps, target)  # (B, S, 2, H, W)
    err = (p[:, None] - mapped).norm(dim=2)  # (B, S, H, W)
    w = valid.float()[:, None]
    count = w.sum((-2, -1)).clamp(min=1.0)
    per_map = (err * w).sum((-2, -1)) / count
    best, index = per_map.min(1)
    chosen = err[torch.arange(len(index)), index]
    head = ((log_err - torch.log(chosen.detach() + 1e-3)).abs() * valid.float()).sum((-2, -1)) / count[:, 0]
    return best, head, index


def mirror_inputs(images: torch.Tensor) -> torch.Tensor:
    """(B, 10, S, S) the inputs of the mirror images, left to right, of ``images`` (B, 10, S, S)
    (:func:`dense_inputs`): the crop's channels flipped and the normals' x (camera frame) negated;
    the crop-constant channels are kept. A cloth's mirror image is the image of a cloth too (the
    mirrored cloth, seen from its back), with the same rest position at each mirrored pixel."""
    out = images.clone()
    out[:, :8] = images[:, :8].flip(-1)
    out[:, 5] = -out[:, 5]
    return out


def output_mask(images: torch.Tensor) -> torch.Tensor:
    """(B, So, So) bool: where the crop's mask channel of ``images`` (B, 10, S, S) shows the cloth,
    at the output's resolution (every other pixel: ``So = S / 2``)."""
    return images[:, 4, ::2, ::2] > 0.5


def predict_dense(model: DenseCorrespondenceNet, obs: Observation, template: Template, *, mirror: bool = False
                  ) -> tuple[torch.Tensor, torch.Tensor, tuple[float, float, float]]:
    """The prediction on one observation: ((2, So, So) ``p``, (So, So) expected error in shorter
    sides, the crop box), in the crop's frame (:func:`crop_camera`).

    With ``mirror`` the prediction is averaged with the one made on the mirror image
    (:func:`mirror_inputs`), flipped back and brought into the same labelling (the symmetry of
    :func:`plane_symmetries` under which the two agree best over the cloth); the expected error is
    then the larger of the two's mean and half their disagreement."""
    images, box = dense_inputs(obs, template, model.config)
    model.eval()
    with torch.no_grad():
        out = (mirror_average(model, images[None], plane_symmetries(template)) if mirror else model(images[None]))[0]
    return out[:2], out[2].exp(), box


def mirror_average(model: DenseCorrespondenceNet, images: torch.Tensor, maps: torch.Tensor) -> torch.Tensor:
    """(B, 3, So, So) the model's output on ``images`` (B, 10, S, S) averaged with its output on
    their mirror images (:func:`mirror_inputs`), flipped back and brought into the same labelling:
    the map of ``maps`` ((S, 2, 2), or (B, S, 2, 2) per image) under which the two agree best over
    the cloth's pixels. Channel 2 is the log of the expected error: the larger of the two's mean and
    half their disagreement."""
    out = model(images)
    back = model(mirror_inputs(images)).flip(-1)
    maps = (maps if maps.ndim == 4 else maps.expand(len(images), -1, -1, -1)).to(out)
    q = torch.einsum("bsij,bjhw->bsihw", maps, back[:, :2])  # (B, S, 2, So, So)
    cloth = output_mask(images).to(out)
    gap = ((out[:, None, :2] - q).norm(dim=2) * cloth[:, None]).sum((2, 3))  # (B, S)
    q = q[torch.arange(len(q)), gap.argmin(1)]
    err = torch.maximum(0.5 * (out[:, 2].exp() + back[:, 2].exp()), 0.5 * (out[:, :2] - q).norm(dim=1))
    return torch.cat([0.5 * (out[:, :2] + q), err.clamp_min(1e-12).log()[:, None]], 1)


def rest_to_uv(template: Template) -> np.ndarray:
    """(3, 2) the affine map from rest coordinates ``[p, 1]`` to the template's UVs (exact on a grid)."""
    p = rest_coordinates(template).numpy()
    a = np.c_[p, np.ones(len(p))]
    return np.linalg.lstsq(a, template.uvs.double().numpy(), rcond=None)[0]


def dense_matches(model: DenseCorrespondenceNet, obs: Observation, template: Template, *, count: int = 400,
                  max_error: float = 0.25, mirror: bool = False, seed: int = 0) -> Matches:
    """Correspondences from the network: up to ``count`` pixels of the observed mask, each tied to
    the template point the network places there.

    Pixels whose expected error is above ``max_error`` (shorter sides) are left out; of the rest,
    ``count`` are drawn evenly (a seeded draw). ``points`` are the observed depth there (NaN where
    it is invalid). ``counts`` says how many pixels the network saw, passed and were kept.
    ``mirror``: average with the mirror image's prediction (:func:`predict_dense`).

    Raises:
        InputError: the template is not a flat grid, or the mask is empty.
    """
    from sft.classical.matching import _depth_points, uv_to_surface

    p, err, box = predict_dense(model, obs, template, mirror=mirror)
    size = p.shape[-1]
    cx, cy, side = box
    v, u = torch.meshgrid(torch.arange(size, dtype=torch.float64), torch.arange(size, dtype=torch.float64), indexing="ij")
    x = cx - 0.5 * side + (u + 0.5) * side / size - 0.5
    y = cy - 0.5 * side + (v + 0.5) * side / size - 0.5
    h, w = obs.mask.shape[-2:]
    xi, yi = x.round().long(), y.round().long()
    inside = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
    on = torch.zeros_like(inside)
    on[inside] = obs.mask[0].cpu()[yi[inside], xi[inside]] & (obs.depth[0].cpu()[yi[inside], xi[inside]] > 0)
    seen = int(on.sum())
    good = on & (err.double() <= max_error)
    idx = torch.nonzero(good.reshape(-1)).reshape(-1).numpy()
    passed = len(idx)
    if len(idx) > count:
        idx = np.sort(np.random.default_rng(seed).choice(idx, size=count, replace=False))
    pix = np.c_[x.reshape(-1).numpy()[idx], y.reshape(-1).numpy()[idx]]
    rest = p.reshape(2, -1).T.double().numpy()[idx]
    half = 0.5 * np.array(template.size) / template.shorter_side
    rest = np.clip(rest, -half + 1e-6, half - 1e-6)
    uv = np.c_[rest, np.ones(len(rest))] @ rest_to_uv(template)
    faces, bary = uv_to_surface(template, uv)
    ok = faces >= 0
    pix, faces, bary = pix[ok], faces[ok], bary[ok]
    points = _depth_points(obs, pix) if len(pix) else np.zeros((0, 3))
    return Matches(pix, faces.astype(np.int64), bary, points, np.zeros(len(pix), bool),
                   {"dense_pixels": seen, "dense_passed": passed, "dense_kept": int(len(pix))}, from_colour=False)


def dense_state(model: DenseCorrespondenceNet, **extra) -> dict:
    """A checkpoint's contents: format, the model config (with the family it covers) and the weights."""
    return {"format": DENSE_FORMAT, "version": 1, "config": model.config.to_dict(),
            "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()}, **extra}


def load_dense_model(path, template: Template | None = None) -> DenseCorrespondenceNet:
    """A :class:`DenseCorrespondenceNet` in eval mode from a checkpoint (``weights_only`` loading).

    Raises:
        InputError: not a readable dense-correspondence checkpoint, weights that do not fit its
            config, or (with ``template``) a template that is not a flat grid, lies outside the
            checkpoint's family or is not the one cloth it was fine-tuned on (the message says
            what differs).
    """
    from sft.learned.checkpoint import build_from_checkpoint

    model, _ = build_from_checkpoint(path, DENSE_FORMAT, "dense-correspondence", DenseNetConfig, DenseCorrespondenceNet)
    if template is not None:
        _check_covers(model, template, path)
    return model


def _check_covers(model: DenseCorrespondenceNet, template: Template, path) -> None:
    """Raise :class:`InputError` saying what differs where ``model`` is not made for ``template``."""
    from sft.learned.general import family_covers

    check_grid_template(template, _NEEDS)
    if model.config.template:
        mine = template_key(template)
        differs = [k for k in sorted(model.config.template) if model.config.template[k] != mine.get(k)]
        if differs:
            raise InputError(f"{path}: made for another cloth (its {', '.join(differs)} differ from this template's)")
    why = family_covers(model.config.family, template) if model.config.family else None
    if why:
        raise InputError(f"{path}: made for another family of cloths: {why}")


_LOADED: dict[tuple, DenseCorrespondenceNet] = {}


def dense_model_for(template: Template, checkpoint: str | os.PathLike | None = None) -> DenseCorrespondenceNet:
    """The dense model in ``checkpoint`` (the shipped family one without) for ``template``, loaded
    once per file.

    Raises:
        InputError: no weights there, not a dense checkpoint, or a template it does not cover.
    """
    path = Path(checkpoint) if checkpoint is not None else DEFAULT_DENSE_CHECKPOINT
    if not path.is_file():
        raise InputError(f"no dense-correspondence weights at {path}")
    key = (str(path), path.stat().st_mtime)
    if key not in _LOADED:
        if len(_LOADED) >= 4:
            _LOADED.pop(next(iter(_LOADED)))
        _LOADED[key] = load_dense_model(path)
    model = _LOADED[key]
    _check_covers(model, template, path)
    return model


def default_dense_model(template: Template) -> tuple[DenseCorrespondenceNet, Path]:
    """The shipped dense model for ``template``: the one fine-tuned for it, where there is one,
    else the family model.

    Raises:
        InputError: no shipped model fits; the message says why for each.
    """
    reasons = []
    for path in (DEFAULT_DENSE_TEMPLATE_CHECKPOINT, DEFAULT_DENSE_CHECKPOINT):
        if not path.is_file():
            reasons.append(f"no weights at {path.name}")
            continue
        try:
            return dense_model_for(template, path), path
        except InputError as exc:
            reasons.append(str(exc))
    raise InputError("no dense-correspondence model fits this template: " + "; ".join(reasons))


def export_dense_weights(src, dst, *, precision: str = "float16", **extra):
    """Write ``src``'s config and weights (no optimizer state) to ``dst`` atomically, in
    ``precision`` (``'float16'`` or ``'int8'``: :func:`sft.learned.checkpoint.write_weights`)."""
    from sft.learned.checkpoint import read_checkpoint_file, write_weights

    return write_weights(read_checkpoint_file(src), ("format", "version", "config"), dst, precision=precision, **extra)
