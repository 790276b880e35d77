"""Atomic file writes: write to a temporary file in the same folder, then rename over the target.

A crash or Ctrl-C therefore leaves either the old file or the new one, never a truncated one.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import cv2
import numpy as np

__all__ = ["read_json", "atomic_write_bytes", "atomic_write_text", "atomic_write_json", "atomic_write_image", "atomic_save_npy"]


def read_json(path: str | os.PathLike, what: str = "file"):
    """Parse a user's JSON file; a missing or malformed one raises :class:`~sft.errors.InputError`
    naming the file (``what`` says what it should have been)."""
    from sft.errors import InputError

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such {what}")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as exc:  # deep nesting: RecursionError
        raise InputError(f"{path}: not valid JSON ({exc})") from None


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        # mkstemp creates 0600 files; give the result the permissions a plain open() would.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | os.PathLike, data) -> Path:
    return atomic_write_text(path, json.dumps(data, indent=2, sort_keys=False) + "\n")


def atomic_write_image(path: str | os.PathLike, image: np.ndarray) -> Path:
    """Write an image through OpenCV's encoder; ``image`` is RGB (H, W, 3) or single-channel (H, W)."""
    image = np.asarray(image)
    if image.ndim == 3 and image.shape[2] == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(Path(path).suffix or ".png", image)
    if not ok:
        raise OSError(f"{path}: OpenCV could not encode the image")
    return atomic_write_bytes(path, buf.tobytes())


def atomic_save_npy(path: str | os.PathLike, array: np.ndarray) -> Path:
    import io

    buf = io.BytesIO()
    np.save(buf, np.asarray(array), allow_pickle=False)
    return atomic_write_bytes(path, buf.getvalue())


def atomic_save_npz(path: str | os.PathLike, **arrays: np.ndarray) -> Path:
    import io

    buf = io.BytesIO()
    np.savez(buf, **{k: np.asarray(v) for k, v in arrays.items()})
    return atomic_write_bytes(path, buf.getvalue())


def cache_dir(kind: str) -> Path | None:
    """The folder for cached ``kind`` files: ``$SFT_CACHE/kind`` (``$SFT_CACHE`` empty: no cache,
    None), else ``~/.cache/sft/kind``. Nothing is created here."""
    root = os.environ.get("SFT_CACHE")
    if root is not None and root.strip() == "":
        return None
    return Path(root or Path.home() / ".cache" / "sft") / kind

