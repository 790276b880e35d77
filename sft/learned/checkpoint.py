"""DeformNet checkpoints: weights, the model config and the template's signature, in one file.

Loaded with ``torch.load(..., weights_only=True)`` only: a checkpoint holds tensors and plain
Python types, never pickled objects. A checkpoint made for another template (vertex count, faces or
size differ) or in another format is refused with a message that says what differs.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import torch

from sft.errors import InputError
from sft.io import atomic_write_bytes
from sft.learned.model import DeformNet, DeformNetConfig
from sft.template import Template

__all__ = ["FORMAT", "PRECISIONS", "VERSION", "template_signature", "save_checkpoint", "read_checkpoint_file",
           "load_checkpoint", "load_model", "export_weights", "float_weights", "write_weights"]

FORMAT = "sft-deformnet"
VERSION = 1
# how exported weights are stored: float16, or int8 with a float32 scale per output channel
PRECISIONS = ("float16", "int8")


def template_signature(template: Template) -> dict:
    """What a model depends on: vertex and face counts, a hash of the faces and UVs, and the size."""
    h = hashlib.sha1(template.faces.numpy().tobytes())
    h.update(template.uvs.numpy().round(5).tobytes())
    w, l = template.size
    return {"num_verts": template.num_verts, "num_faces": template.num_faces, "topology_sha1": h.hexdigest(),
            "size": [round(float(w), 5), round(float(l), 5)]}


def save_checkpoint(path: str | os.PathLike, model: DeformNet, template: Template, **extra) -> Path:
    """Write weights + config + template signature atomically; ``extra`` (optimizer state, epoch,
    history, ...) must be tensors or plain types."""
    import io

    state = {"format": FORMAT, "version": VERSION, "config": model.config.to_dict(),
             "template": template_signature(template),
             "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()}, **extra}
    buf = io.BytesIO()
    torch.save(state, buf)
    return atomic_write_bytes(Path(path), buf.getvalue())


def read_checkpoint_file(path: str | os.PathLike):
    """What a checkpoint file holds (``torch.load`` with ``weights_only=True``, on the CPU).

    Raises:
        InputError: no such file, or not a readable torch file (truncated, corrupted).
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such checkpoint file")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # truncated, corrupted or not a torch file
        raise InputError(f"{path}: not a readable checkpoint ({type(exc).__name__}: {exc})") from exc


def build_from_checkpoint(path: str | os.PathLike, fmt: str, what: str, config_cls, model_cls):
    """``(model, state)``: the model a checkpoint of format ``fmt`` describes (``config_cls(**config)``,
    ``model_cls(config)``, its weights in float32), in eval mode, and the file's contents.

    Raises:
        InputError: not a readable ``what`` checkpoint, or weights that do not fit its config.
    """
    path = Path(path)
    state = read_checkpoint_file(path)
    # `type(...) is` first: comparing a tensor stored there with `!=` gives a tensor, not a bool.
    if not isinstance(state, dict) or type(state.get("format")) is not str or state["format"] != fmt:
        found = state.get("format") if isinstance(state, dict) else type(state).__name__
        raise InputError(f"{path}: not a {what} checkpoint (format {found!r}, expected {fmt!r})")
    try:
        model = model_cls(config_cls(**state["config"]))
        model.load_state_dict(float_weights(state))
    except (TypeError, ValueError, RuntimeError, KeyError) as exc:
        raise InputError(f"{path}: the weights do not fit the model ({type(exc).__name__}: {exc})") from None
    model.history = list(state.get("history", []))
    return model.eval(), state


def load_checkpoint(path: str | os.PathLike) -> dict:
    """The checkpoint's contents, checked for format and version."""
    path = Path(path)
    state = read_checkpoint_file(path)
    # `type(...) is` first: comparing a tensor stored there with `!=` gives a tensor, not a bool.
    if not isinstance(state, dict) or type(state.get("format")) is not str or state["format"] != FORMAT:
        raise InputError(f"{path}: not an sft DeformNet checkpoint (format {state.get('format') if isinstance(state, dict) else type(state).__name__!r})")
    if type(state.get("version")) is not int or state["version"] != VERSION:
        raise InputError(f"{path}: checkpoint format version {state.get('version')}, this sft reads version {VERSION}")
    return state


def load_model(path: str | os.PathLike, template: Template, *, device: torch.device | str = "cpu") -> DeformNet:
    """A DeformNet in eval mode from ``path``, refusing one made for another template."""
    state = load_checkpoint(path)
    expected, found = template_signature(template), state.get("template")
    if not isinstance(found, dict):
        raise InputError(f"{path}: the checkpoint has no template signature")
    diff = [f"{k}: checkpoint {found.get(k)!r}, template {v!r}" for k, v in expected.items() if found.get(k) != v]
    if diff:
        raise InputError(f"{path}: made for another template ({'; '.join(diff)})")
    config = _config(path, state)
    try:
        model = DeformNet(config, template.uvs)
        # Shipped weights are stored in float16 or int8 (smaller); the model runs in float32.
        model.load_state_dict(float_weights(state))
    except (TypeError, ValueError, RuntimeError, KeyError) as exc:  # RuntimeError: missing, unexpected or misshapen weights
        raise InputError(f"{path}: the weights do not fit the model ({type(exc).__name__}: {exc})") from None
    return model.to(device).eval()


def _config(path: Path, state: dict) -> DeformNetConfig:
    """The model config, checked against the shapes of the stored weights before any model is built:
    a corrupt config could ask for a model of any size (10^11 decoder layers) first."""
    weights = state.get("state_dict")
    if not isinstance(weights, dict) or not all(isinstance(v, torch.Tensor) for v in weights.values()):
        raise InputError(f"{path}: 'state_dict' must map parameter names to tensors")
    try:
        config = DeformNetConfig(**state.get("config"))
    except (TypeError, ValueError, OverflowError) as exc:
        raise InputError(f"{path}: bad model config ({type(exc).__name__}: {exc})") from None
    # Sizes of at least 1 (fourier_frequencies: 0): a 0 would let an empty weight hide any other size.
    sizes = {k: getattr(config, k) for k in ("hidden_dim", "feature_dim", "decoder_layers", "fourier_frequencies")}
    bad = [f"{k}={v!r}" for k, v in sizes.items() if type(v) is not int or v < (k != "fourier_frequencies")]
    if bad:
        raise InputError(f"{path}: bad model config (sizes must be positive integers, got {', '.join(bad)})")
    shapes = {k: tuple(v.shape) for k, v in weights.items()}
    encoders = 1 if config.encoder == "resnet18-half" else len(config.modalities)
    local = 2 + 4 * config.fourier_frequencies if config.use_fourier else 2
    wanted = {"head.weight": (3, config.hidden_dim), "first_global.weight": (config.hidden_dim, config.feature_dim * encoders),
              "first_local.weight": (config.hidden_dim, local)}
    diff = [f"{k}: config says {v}, weights {shapes.get(k)}" for k, v in wanted.items() if shapes.get(k) != v]
    body = sum(1 for k in shapes if k.startswith("body.") and k.endswith(".weight"))
    if body != config.decoder_layers - 2:
        diff.append(f"decoder_layers: config says {config.decoder_layers}, weights have {body + 2}")
    if diff:
        raise InputError(f"{path}: the config does not match the stored weights ({'; '.join(diff)})")
    return config


def export_weights(src: str | os.PathLike, dst: str | os.PathLike, *, precision: str = "float16", **extra) -> Path:
    """Write ``src``'s weights, config and template signature (no optimizer state) to ``dst``, in
    ``precision`` (:data:`PRECISIONS`; see :func:`write_weights`)."""
    return write_weights(load_checkpoint(src), ("format", "version", "config", "template"), dst, precision=precision,
                         **extra)


def write_weights(state: dict, keys, dst: str | os.PathLike, *, precision: str = "float16", **extra) -> Path:
    """Write ``state``'s ``keys``, its weights, its history and ``extra`` to ``dst`` atomically
    (what a shipped checkpoint holds: no optimizer state).

    ``precision``: ``'float16'`` (every floating tensor in half precision) or ``'int8'`` (the
    weights of two or more dimensions, convolution kernels and linear maps, as int8 with a float32
    scale per output channel, kept under ``'int8_scales'``: about half float16's size; the other
    tensors in float16). :func:`float_weights` reads both back in float32.

    Raises:
        InputError: an unknown ``precision``.
    """
    import io

    if precision not in PRECISIONS:
        raise InputError(f"precision must be one of {list(PRECISIONS)}, got {precision!r}")
    out = {k: state[k] for k in keys}
    weights, scales = {}, {}
    for k, v in state["state_dict"].items():
        if precision == "int8" and v.is_floating_point() and v.ndim >= 2:
            v = v.float()
            scale = v.abs().amax(dim=tuple(range(1, v.ndim))).clamp_min(1e-30) / 127.0
            weights[k] = torch.round(v / scale.view(-1, *(1,) * (v.ndim - 1))).clamp(-127, 127).to(torch.int8)
            scales[k] = scale
        else:
            weights[k] = v.half() if v.is_floating_point() else v
    out["state_dict"] = weights
    if scales:
        out["int8_scales"] = scales
    out["history"] = state.get("history", [])
    out.update(extra)
    buf = io.BytesIO()
    torch.save(out, buf)
    return atomic_write_bytes(Path(dst), buf.getvalue())


def float_weights(state: dict) -> dict:
    """The float32 state dict of a checkpoint's contents, however its weights are stored (float32,
    float16, or int8 with per-channel scales: :func:`write_weights`); other tensors as they are.

    Raises:
        KeyError, ValueError: an int8 weight without its scale, or a scale of the wrong shape.
    """
    scales = state.get("int8_scales", {})
    out = {}
    for k, v in state["state_dict"].items():
        if v.dtype == torch.int8:
            scale = scales[k]
            if not isinstance(scale, torch.Tensor) or scale.shape != v.shape[:1]:
                raise ValueError(f"the int8 weight {k} has no per-channel scale of shape {tuple(v.shape[:1])}")
            out[k] = v.float() * scale.float().view(-1, *(1,) * (v.ndim - 1))
        else:
            out[k] = v.float() if v.is_floating_point() else v
    return out
