"""The family DeformNet: one network for every rectangular grid cloth of a :class:`~sft.family.ClothFamily`.

What makes it independent of one template:

- **Queries, not a fixed vertex list.** Each vertex is asked for by its rest position in units of
  the cloth's shorter side (``x / s`` in [-1/2, 1/2], ``y / s`` in [-a/2, a/2] for aspect ``a``),
  with Fourier features of it and ``log a``; any grid, any vertex count.
- **Crops, not whole frames.** The network sees a square crop around the cloth's mask, resized to
  ``image_size``: colour and normals on the cloth, depth relative to its median over the mask in
  shorter sides, and the mask. Global inputs say what the crop cannot: the camera's rotation
  relative to the placement frame, the crop's width in shorter sides, the aspect, and whether there
  is colour at all (without it the colour channels are zero: one model serves RGB-D and depth-only
  cameras; training drops the colour of some samples).
- **Output in the placement frame, in shorter sides.** As the template DeformNet
  (:mod:`sft.learned.model`), the prediction is a displacement from the flat template placed at the
  observed footprint (:mod:`sft.learned.placement`): ``verts = placed + s R d``.
- **Up to the cloth's symmetries.** With a new texture per sample (or none), nothing in the image
  says which corner is which; training takes the minimum of the loss over the grid's relabellings
  (:func:`sft.family.grid_relabellings`) and the network learns one labelling consistently. The
  fit then chooses the labelling (the texture matches, where there is texture).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import torch
from torch import nn

from sft.errors import InputError
from sft.learned.model import _mlp_body, _small_cnn, pixel_coords
from sft.observation import Observation
from sft.template import Template

__all__ = ["FamilyNetConfig", "FamilyDeformNet", "vertex_queries", "crop_inputs", "crop_width", "global_inputs", "check_grid_template",
           "family_covers", "prepare", "predict_family", "FAMILY_FORMAT", "family_state", "load_family_model",
           "export_family_weights",
           "IMAGE_CHANNELS", "GLOBAL_DIM"]

IMAGE_CHANNELS = 8  # rgb (3), relative depth (1), mask (1), normals (3)
GLOBAL_DIM = 12  # camera-from-placement rotation (9), crop width in shorter sides, log aspect, has colour
_COORDS = 2


@dataclass
class FamilyNetConfig:
    """Everything needed to rebuild a :class:`FamilyDeformNet` (plain types; stored in checkpoints).

    ``family`` is the :class:`~sft.family.ClothFamily` the weights were trained on (as a dict).
    ``crop_margin``: the crop's side is the mask's bounding box's longer side times ``1 + 2 margin``.
    """

    image_size: int = 128
    feature_dim: int = 256
    hidden_dim: int = 256
    decoder_layers: int = 5
    fourier_frequencies: int = 6
    crop_margin: float = 0.1
    family: dict = field(default_factory=dict)
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in ("image_size", "feature_dim", "hidden_dim", "decoder_layers", "fourier_frequencies"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise InputError(f"{name} must be a positive integer, got {value!r}")
        if isinstance(self.crop_margin, bool) or not isinstance(self.crop_margin, (int, float)):
            raise InputError(f"crop_margin must be a number, got {self.crop_margin!r}")
        if not isinstance(self.family, dict) or not isinstance(self.extra, dict):
            raise InputError("family and extra must be JSON objects")
        if int(self.image_size) != self.image_size or self.image_size < 16:
            raise InputError(f"image_size must be an integer >= 16, got {self.image_size!r}")
        if self.decoder_layers < 2:
            raise InputError(f"decoder_layers must be >= 2, got {self.decoder_layers}")
        if not 0 <= self.crop_margin < 1:
            raise InputError(f"crop_margin must lie in [0, 1), got {self.crop_margin}")

    def to_dict(self) -> dict:
        return asdict(self)


def check_grid_template(template: Template, needs: str = "the family DeformNet") -> tuple[int, int]:
    """``(ny, nx)`` of a flat rectangular grid template (``needs``: what the message says needs one).

    Raises:
        InputError: the template is not a regular grid lying flat, which the family model needs.
    """
    if template.grid_shape is None:
        raise InputError(f"template {template.name!r} is not a regular grid; {needs} needs a grid cloth "
                         "(make one with `sft template grid`)")
    z = template.verts[:, 2]
    if float(z.max() - z.min()) > 1e-4 * template.shorter_side:
        raise InputError(f"template {template.name!r} does not lie flat; {needs} needs a flat grid")
    return template.grid_shape


def vertex_queries(rest: torch.Tensor, shorter_side: float, frequencies: int) -> torch.Tensor:
    """Per-vertex query features of a flat grid's rest positions.

    Args:
        rest: (..., V, 3) rest vertices (flat, z = 0), centred or not.
        shorter_side: the cloth's shorter side ``s``.
        frequencies: Fourier frequencies ``K``.

    Returns:
        (..., V, 3 + 4 K): ``p = (x, y) / s`` about the grid's centre, ``log a`` (``a`` the aspect),
        then ``sin`` and ``cos`` of ``2^k pi p`` for ``k < K``.
    """
    xy = rest[..., :2]
    centre = 0.5 * (xy.amin(-2, keepdim=True) + xy.amax(-2, keepdim=True))
    p = (xy - centre) / shorter_side
    span = (xy.amax(-2) - xy.amin(-2)) / shorter_side  # (..., 2)
    log_aspect = torch.log(span.amax(-1).clamp(min=1e-6) / span.amin(-1).clamp(min=1e-6))
    scales = (2.0 ** torch.arange(frequencies, dtype=rest.dtype, device=rest.device)) * math.pi
    x = p[..., None, :] * scales[:, None]
    return torch.cat([p, log_aspect[..., None, None].expand(*p.shape[:-1], 1), torch.sin(x).flatten(-2),
                      torch.cos(x).flatten(-2)], dim=-1)


def _crop_box(mask: torch.Tensor, margin: float) -> tuple[float, float, float]:
    """(cx, cy, side) in pixels of the square crop around a (H, W) bool mask."""
    ys, xs = torch.nonzero(mask, as_tuple=True)
    if len(xs) == 0:
        raise InputError("the observation's mask is empty: nothing to crop for the network")
    x0, x1 = float(xs.min()), float(xs.max()) + 1.0
    y0, y1 = float(ys.min()), float(ys.max()) + 1.0
    side = max(x1 - x0, y1 - y0, 4.0) * (1.0 + 2.0 * margin)
    return 0.5 * (x0 + x1), 0.5 * (y0 + y1), side


def crop_inputs(obs: Observation, shorter_side: float, *, size: int, margin: float, has_rgb: bool = True
                ) -> tuple[torch.Tensor, float]:
    """The network's image channels: a square crop about the mask, resized to ``size`` x ``size``.

    Returns:
        ((8, size, size) float32: colour on the cloth in [-1, 1] (0 without colour), depth minus its
        median over the mask in shorter sides (0 off the mask or invalid), the mask, the normals on
        the cloth; the crop's side in pixels).
    """
    from kornia.geometry.transform import crop_and_resize

    mask = obs.mask[0].cpu()
    valid = mask & (obs.depth[0].cpu() > 0)
    cx, cy, side = _crop_box(mask, margin)
    depth = obs.depth[0].cpu().float()
    median = float(depth[valid].median()) if valid.any() else 1.0
    m = mask.float()[None]
    rgb = (obs.rgb.cpu().float() * 2.0 - 1.0) * m if has_rgb else torch.zeros(3, *mask.shape)
    rel = torch.where(valid, (depth - median) / shorter_side, torch.zeros_like(depth))[None]
    normals = obs.normals.cpu().float() * m
    stack = torch.cat([rgb, rel, m, normals], 0)[None]
    h = 0.5 * side
    box = torch.tensor([[[cx - h, cy - h], [cx + h, cy - h], [cx + h, cy + h], [cx - h, cy + h]]], dtype=torch.float32)
    out = crop_and_resize(stack, box, (size, size), mode="bilinear", align_corners=False)[0]
    # The mask channel decides where the cloth is after resampling: keep the others to it.
    inside = (out[4:5] > 0.5).float()
    out = torch.cat([out[:4] * inside, inside, out[5:] * inside], 0)
    return out, side


def global_inputs(obs: Observation, rotation: torch.Tensor, template: Template, crop_side: float, has_rgb: bool
                  ) -> torch.Tensor:
    """(12,) float32: the camera-from-placement rotation (row-major), the crop's width at the cloth's
    median depth in shorter sides, ``log`` of the aspect, and 1 with colour (0 without)."""
    r_wc = obs.camera.world_to_camera[0, :3, :3].cpu().double()
    r = (r_wc @ rotation.cpu().double()).float().reshape(9)
    w, h = template.size
    aspect = max(w, h) / min(w, h)
    return torch.cat([r, torch.tensor([crop_width(obs, template, crop_side), math.log(aspect), 1.0 if has_rgb else 0.0])])


def crop_width(obs: Observation, template: Template, crop_side: float) -> float:
    """The crop's width (``crop_side`` pixels) at the cloth's median depth, in shorter sides."""
    valid = obs.mask[0].cpu() & (obs.depth[0].cpu() > 0)
    depth = float(obs.depth[0].cpu()[valid].median()) if valid.any() else 1.0
    return crop_side * depth / float(obs.camera.intrinsics[0, 0, 0]) / template.shorter_side


class FamilyDeformNet(nn.Module):
    """(crop images, global inputs, vertex queries) -> per-vertex displacements in shorter sides.

    One strided CNN over the stacked channels (plus pixel coordinates), the global inputs
    concatenated to its features, and an MLP decoder whose first layer is factored as in
    :class:`~sft.learned.model.DeformNet` (the global part once per image, the query part per vertex).
    """

    def __init__(self, config: FamilyNetConfig):
        super().__init__()
        self.config = c = config
        self.encoder = _small_cnn(IMAGE_CHANNELS + _COORDS, c.feature_dim)
        query_dim = 3 + 4 * c.fourier_frequencies
        self.first_global = nn.Linear(c.feature_dim + GLOBAL_DIM, c.hidden_dim)
        self.first_local = nn.Linear(query_dim, c.hidden_dim, bias=False)
        self.body = _mlp_body(c.hidden_dim, c.decoder_layers - 2)
        self.head = nn.Linear(c.hidden_dim, 3)
        nn.init.zeros_(self.head.weight)  # start at the flat placement
        nn.init.zeros_(self.head.bias)

    def forward(self, images: torch.Tensor, globals_: torch.Tensor, queries: torch.Tensor) -> torch.Tensor:
        """images: (B, 8, S, S); globals_: (B, 12); queries: (B, V, Q). Returns (B, V, 3)."""
        g = torch.cat([self.encoder(torch.cat([images, pixel_coords(images)], 1)), globals_], 1)
        hid = self.first_global(g)[:, None, :] + self.first_local(queries)
        return self.head(self.body(torch.relu(hid)))


def family_covers(family: dict, template: Template) -> str | None:
    """Why the family's model should not be used for ``template`` (None when it may be): a grid of
    an aspect beyond the family's range by more than 20%."""
    from sft.family import ClothFamily

    fam = ClothFamily.from_dict(family)
    w, h = template.size
    aspect = max(w, h) / min(w, h)
    top = max(fam.aspects) if fam.aspects else fam.aspect[1]
    low = min(fam.aspects) if fam.aspects else fam.aspect[0]
    if aspect > 1.2 * top or aspect < low / 1.2:
        return f"the template's aspect 1:{aspect:.2f} is outside the model's family (1:{low:g} to 1:{top:g})"
    return None


def prepare(obs: Observation, template: Template, config: FamilyNetConfig, placed_rot=None
            ) -> dict[str, torch.Tensor]:
    """Every input of one observation: ``images`` (8, S, S), ``globals`` (12,), ``queries`` (V, Q),
    ``placed`` (V, 3), ``rot`` (3, 3)."""
    check_grid_template(template)
    has_rgb = bool(getattr(obs, "has_rgb", True))
    from sft.learned.placement import placement

    placed, rot = placement(obs, template) if placed_rot is None else placed_rot
    images, side = crop_inputs(obs, template.shorter_side, size=int(config.image_size), margin=config.crop_margin,
                               has_rgb=has_rgb)
    return {"images": images, "globals": global_inputs(obs, rot, template, side, has_rgb),
            "queries": vertex_queries(template.verts.float(), template.shorter_side, config.fourier_frequencies),
            "placed": placed.float(), "rot": rot.float()}


def predict_family(model: FamilyDeformNet, obs: Observation, template: Template) -> torch.Tensor:
    """(V, 3) vertices the family model predicts for ``obs``."""
    x = prepare(obs, template, model.config)
    model.eval()
    with torch.no_grad():
        d = model(x["images"][None], x["globals"][None], x["queries"][None])[0]
    return x["placed"] + template.shorter_side * d @ x["rot"].T


FAMILY_FORMAT = "sft-deformnet-family"


def family_state(model: FamilyDeformNet, **extra) -> dict:
    """A checkpoint's contents: format, the model config (with the family it covers) and the weights."""
    return {"format": FAMILY_FORMAT, "version": 1, "config": model.config.to_dict(),
            "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()}, **extra}


def load_family_model(path, template: Template | None = None) -> FamilyDeformNet:
    """A :class:`FamilyDeformNet` in eval mode from a family checkpoint (``torch.load`` with
    ``weights_only=True``).

    Raises:
        InputError: not a readable family checkpoint, weights that do not fit its config, or (with
            ``template``) a template that is not a flat grid or lies outside the checkpoint's family
            (the message says what differs).
    """
    from sft.learned.checkpoint import build_from_checkpoint

    model, _ = build_from_checkpoint(path, FAMILY_FORMAT, "family DeformNet", FamilyNetConfig, FamilyDeformNet)
    if template is not None:
        check_grid_template(template)
        why = family_covers(model.config.family, template)
        if why:
            raise InputError(f"{path}: made for another family of cloths: {why}")
    return model


def export_family_weights(src, dst, *, precision: str = "float16", **extra):
    """Write ``src``'s config and weights (no optimizer state) to ``dst`` atomically, in
    ``precision`` (``'float16'`` or ``'int8'``: :func:`sft.learned.checkpoint.write_weights`)."""
    from sft.learned.checkpoint import read_checkpoint_file, write_weights

    return write_weights(read_checkpoint_file(src), ("format", "version", "config"), dst, precision=precision, **extra)
