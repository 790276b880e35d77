"""DeformNet (report section 3.1): image encoders, Fourier features of the template UVs, and an MLP
decoder of per-vertex displacements from the template's rest shape.

Encoders (``encoder``):
- ``'small'``: one 6-layer strided CNN per modality (small enough to train on a CPU);
- ``'resnet18'``: one ResNet-18 per modality (the report's), written here in plain torch so that no
  torchvision is needed; no pretrained weights (none can be downloaded here);
- ``'resnet18-half'``: one half-width ResNet-18 shared by the stacked channels.

The decoder's first layer is factored: ``W [g; f_i] = W_g g + W_f f_i``, so the global feature is
projected once per image instead of once per vertex (same function, less work).
"""

from __future__ import annotations

from sft.errors import InputError

import math
import numbers
from dataclasses import asdict, dataclass, field

import torch
from torch import nn

__all__ = ["DeformNetConfig", "DeformNet", "fourier_features", "MODALITIES", "ENCODERS"]

MODALITIES = ("rgb", "depth", "normals")
ENCODERS = ("small", "resnet18", "resnet18-half")
_CHANNELS = {"rgb": 3, "depth": 2, "normals": 3}  # depth carries its validity mask as a second channel
_COORDS = 2  # pixel coordinates appended to every encoder's input (CoordConv)


@dataclass
class DeformNetConfig:
    """Everything needed to rebuild the model; stored in checkpoints (plain types only).

    ``depth_offset`` and ``depth_scale`` normalise the depth channel: ``(d - offset) / scale`` where
    valid, 0 elsewhere. ``output_scale`` (the template's shorter side) multiplies the decoder's output,
    so that the network works in units of the cloth's size (Adam's steps are then the right size).
    ``relative_to``: ``'placement'`` (displacements in the frame of the flat template placed at the
    observed footprint, :mod:`sft.learned.placement`) or ``'rest'`` (the report's: from the rest
    template in world coordinates). ``image_size`` is (H, W); ``num_verts`` the template's vertex count.
    """

    num_verts: int
    image_size: tuple[int, int] = (128, 128)
    encoder: str = "small"
    modalities: tuple[str, ...] = MODALITIES
    feature_dim: int = 256
    hidden_dim: int = 256
    decoder_layers: int = 5
    fourier_frequencies: int = 10
    use_fourier: bool = True
    depth_offset: float = 0.0
    depth_scale: float = 1.0
    output_scale: float = 1.0
    relative_to: str = "placement"
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in ("num_verts", "feature_dim", "hidden_dim", "decoder_layers", "fourier_frequencies"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
                raise InputError(f"{name} must be a positive integer, got {value!r}")
        for name in ("depth_offset", "depth_scale", "output_scale"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
                raise InputError(f"{name} must be a finite number, got {value!r}")
        size = self.image_size
        if not (isinstance(size, (tuple, list)) and len(size) == 2
                and all(isinstance(x, numbers.Integral) and not isinstance(x, bool) and x >= 1 for x in size)):
            raise InputError(f"image_size must be two positive integers (H, W), got {size!r}")
        self.image_size = tuple(int(x) for x in size)
        self.modalities = tuple(self.modalities)
        if self.encoder not in ENCODERS:
            raise InputError(f"encoder must be one of {ENCODERS}, got {self.encoder!r}")
        bad = [m for m in self.modalities if m not in MODALITIES]
        if bad or not self.modalities:
            raise InputError(f"modalities must be a non-empty subset of {MODALITIES}, got {self.modalities}")
        if self.relative_to not in ("rest", "placement"):
            raise InputError(f"relative_to must be 'rest' or 'placement', got {self.relative_to!r}")
        if self.decoder_layers < 2:
            raise InputError(f"decoder_layers must be >= 2, got {self.decoder_layers}")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["image_size"] = list(self.image_size)
        d["modalities"] = list(self.modalities)
        return d


def fourier_features(uv: torch.Tensor, frequencies: int) -> torch.Tensor:
    """(..., 2) UVs -> (..., 2 + 4 * frequencies): the UVs, then sin and cos of 2^k pi uv, k < frequencies."""
    scales = (2.0 ** torch.arange(frequencies, dtype=uv.dtype, device=uv.device)) * math.pi
    x = uv[..., None, :] * scales[:, None]  # (..., K, 2)
    return torch.cat([uv, torch.sin(x).flatten(-2), torch.cos(x).flatten(-2)], dim=-1)


def pixel_coords(like: torch.Tensor) -> torch.Tensor:
    """(B, 2, H, W) pixel coordinates in [-1, 1] (y, then x) for a (B, C, H, W) batch ``like``, in
    its dtype and device: the CoordConv channels the encoders see."""
    b, _, h, w = like.shape
    ys = torch.linspace(-1.0, 1.0, h, dtype=like.dtype, device=like.device)
    xs = torch.linspace(-1.0, 1.0, w, dtype=like.dtype, device=like.device)
    return torch.stack(torch.meshgrid(ys, xs, indexing="ij"))[None].expand(b, -1, -1, -1)


def _mlp_body(width: int, layers: int) -> nn.Sequential:
    """``layers`` hidden ``Linear(width, width)`` + ReLU pairs (the decoder between its first layer and head)."""
    body: list[nn.Module] = []
    for _ in range(layers):
        body += [nn.Linear(width, width), nn.ReLU(inplace=True)]
    return nn.Sequential(*body)


def _small_cnn(in_ch: int, out_dim: int) -> nn.Module:
    chans = [in_ch, 32, 64, 96, 128, 192, 256]
    layers: list[nn.Module] = []
    for a, b in zip(chans[:-1], chans[1:]):
        layers += [nn.Conv2d(a, b, 3, stride=2, padding=1, bias=False), nn.BatchNorm2d(b), nn.ReLU(inplace=True)]
    layers += [nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Linear(chans[-1], out_dim)]
    return nn.Sequential(*layers)


class _BasicBlock(nn.Module):
    def __init__(self, a: int, b: int, stride: int):
        super().__init__()
        self.conv1 = nn.Conv2d(a, b, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(b)
        self.conv2 = nn.Conv2d(b, b, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(b)
        self.down = None if stride == 1 and a == b else nn.Sequential(nn.Conv2d(a, b, 1, stride, bias=False), nn.BatchNorm2d(b))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = torch.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return torch.relu(y + (x if self.down is None else self.down(x)))


def _resnet18(in_ch: int, out_dim: int, width: int = 64) -> nn.Module:
    """ResNet-18 (He et al. 2016): 7x7 stem, four stages of two basic blocks, global average pool."""
    w = [width, 2 * width, 4 * width, 8 * width]
    layers: list[nn.Module] = [nn.Conv2d(in_ch, w[0], 7, 2, 3, bias=False), nn.BatchNorm2d(w[0]), nn.ReLU(inplace=True),
                               nn.MaxPool2d(3, 2, 1)]
    prev = w[0]
    for i, c in enumerate(w):
        layers += [_BasicBlock(prev, c, 1 if i == 0 else 2), _BasicBlock(c, c, 1)]
        prev = c
    layers += [nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Linear(prev, out_dim)]
    return nn.Sequential(*layers)


class DeformNet(nn.Module):
    """Images -> per-vertex displacements (B, V, 3) from the template's rest positions.

    Args:
        config: :class:`DeformNetConfig`.
        uvs: (V, 2) template UVs (a buffer of the model, saved with it).
    """

    def __init__(self, config: DeformNetConfig, uvs: torch.Tensor):
        super().__init__()
        if uvs.shape != (config.num_verts, 2):
            raise ValueError(f"uvs must have shape ({config.num_verts}, 2), got {tuple(uvs.shape)}")
        self.config = config
        c = config
        if c.encoder == "resnet18-half":
            in_ch = sum(_CHANNELS[m] for m in c.modalities) + _COORDS
            self.encoders = nn.ModuleDict({"stacked": _resnet18(in_ch, c.feature_dim, width=32)})
        else:
            make = _small_cnn if c.encoder == "small" else _resnet18
            self.encoders = nn.ModuleDict({m: make(_CHANNELS[m] + _COORDS, c.feature_dim) for m in c.modalities})
        global_dim = c.feature_dim * len(self.encoders)
        self.register_buffer("uv_features", fourier_features(uvs.float(), c.fourier_frequencies) if c.use_fourier else uvs.float())
        local_dim = self.uv_features.shape[1]
        self.first_global = nn.Linear(global_dim, c.hidden_dim)
        self.first_local = nn.Linear(local_dim, c.hidden_dim, bias=False)
        self.body = _mlp_body(c.hidden_dim, c.decoder_layers - 2)
        self.head = nn.Linear(c.hidden_dim, 3)
        nn.init.zeros_(self.head.weight)  # start at the rest template
        nn.init.zeros_(self.head.bias)

    def inputs(self, rgb: torch.Tensor, depth: torch.Tensor, normals: torch.Tensor) -> dict[str, torch.Tensor]:
        """Normalised network inputs per modality from (B, 3, H, W) rgb in [0, 1], (B, 1, H, W) depth
        (0 = invalid) and (B, 3, H, W) unit normals."""
        c = self.config
        for name, x, ch in (("rgb", rgb, 3), ("depth", depth, 1), ("normals", normals, 3)):
            if x.ndim != 4 or x.shape[1] != ch:
                raise ValueError(f"{name} must have shape (B, {ch}, H, W), got {tuple(x.shape)}")
            if tuple(x.shape[-2:]) != c.image_size:
                raise InputError(f"{name} is {tuple(x.shape[-2:])} (H, W) but the model was trained on {c.image_size}")
        valid = (depth > 0).to(depth.dtype)
        d = torch.where(depth > 0, (depth - c.depth_offset) / c.depth_scale, torch.zeros_like(depth))
        return {"rgb": rgb * 2.0 - 1.0, "depth": torch.cat([d, valid], 1), "normals": normals}

    def forward(self, rgb: torch.Tensor, depth: torch.Tensor, normals: torch.Tensor) -> torch.Tensor:
        """Returns (B, V, 3) displacements."""
        x = self.inputs(rgb, depth, normals)
        # Global pooling forgets where things are; the cloth's position in the image is what places
        # it in the world, so every encoder also sees the pixel coordinates (CoordConv).
        coords = pixel_coords(rgb)
        if "stacked" in self.encoders:
            feats = [self.encoders["stacked"](torch.cat([x[m] for m in self.config.modalities] + [coords], 1))]
        else:
            feats = [self.encoders[m](torch.cat([x[m], coords], 1)) for m in self.config.modalities]
        g = torch.cat(feats, dim=1)  # (B, G)
        h = self.first_global(g)[:, None, :] + self.first_local(self.uv_features.to(g.dtype))[None]  # (B, V, H)
        h = self.body(torch.relu(h))
        return self.head(h) * self.config.output_scale
