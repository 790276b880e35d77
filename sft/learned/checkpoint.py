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

__all__ = ["FORMAT", "VERSION", "template_signature", "save_checkpoint", "load_checkpoint", "load_model", "export_weights"]

FORMAT = "sft-deformnet"
VERSION = 1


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


def load_checkpoint(path: str | os.PathLike) -> dict:
    """The checkpoint's contents, checked for format and version."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such checkpoint file")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # truncated, corrupted or not a torch file
        raise InputError(f"{path}: not a readable checkpoint ({type(exc).__name__}: {exc})") from exc
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise InputError(f"{path}: not an sft DeformNet checkpoint (format {state.get('format') if isinstance(state, dict) else type(state).__name__!r})")
    if state.get("version") != VERSION:
        raise InputError(f"{path}: checkpoint format version {state.get('version')}, this sft reads version {VERSION}")
    return state


def load_model(path: str | os.PathLike, template: Template, *, device: torch.device | str = "cpu") -> DeformNet:
    """A DeformNet in eval mode from ``path``, refusing one made for another template."""
    state = load_checkpoint(path)
    expected, found = template_signature(template), state["template"]
    diff = [f"{k}: checkpoint {found.get(k)!r}, template {v!r}" for k, v in expected.items() if found.get(k) != v]
    if diff:
        raise InputError(f"{path}: made for another template ({'; '.join(diff)})")
    config = DeformNetConfig(**state["config"])
    model = DeformNet(config, template.uvs)
    # Shipped weights are stored in float16 (half the size); the model runs in float32.
    model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in state["state_dict"].items()})
    return model.to(device).eval()


def export_weights(src: str | os.PathLike, dst: str | os.PathLike, **extra) -> Path:
    """Write ``src``'s weights, config and template signature (no optimizer state) in float16 to ``dst``."""
    import io

    state = load_checkpoint(src)
    out = {k: state[k] for k in ("format", "version", "config", "template")}
    out["state_dict"] = {k: v.half() if v.is_floating_point() else v for k, v in state["state_dict"].items()}
    out["history"] = state.get("history", [])
    out.update(extra)
    buf = io.BytesIO()
    torch.save(out, buf)
    return atomic_write_bytes(Path(dst), buf.getvalue())
