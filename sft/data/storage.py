"""On-disk layout of a dataset split: one memory-mappable ``.npy`` per field, and ``meta.json``.

::

    DIR/<split>/meta.json          settings, seeds, versions, quality report
    DIR/<split>/rgb.npy            uint8   (N, H, W, 3)
    DIR/<split>/depth.npy          uint16  (N, H, W)     z-depth x meta["depth_scale"], 0 = invalid
    DIR/<split>/normals.npy        int8    (N, H, W, 3)  round(127 n), camera frame
    DIR/<split>/mask.npy           bool    (N, H, W)
    DIR/<split>/verts.npy          float32 (N, V, 3)     ground-truth vertices, template order
    DIR/<split>/intrinsics.npy     float32 (N, 3, 3)
    DIR/<split>/world_to_camera.npy float32 (N, 4, 4)
    DIR/<split>/steps.npy, settled.npy   simulator steps and whether it settled before the cap
    DIR/<split>/seconds.npy        float32 (N,)  wall time per sample (the only non-deterministic field)
    DIR/<split>/done.npy           uint8   (N,)  1 once every field of the sample is on disk

A split of a cloth family (``sft generate --family``) also holds, per sample, ``cloth.npy`` float64
(N, 6) (its :class:`sft.family.ClothSpec` as width, height, nx, ny, texture code, texture seed),
``num_verts.npy`` int32 (N,) (``verts`` is zero-padded beyond it) and ``depth_scale.npy`` float64
(N,); a split of mixed presets ``preset.npy`` int8 (N,) (index into the sorted preset names of
``meta["preset"]``).

A split of sequences (``sft generate --sequence N --fps F``) also holds, per sample, its N frames:
``seq_rgb`` uint8 (N_s, N, H, W, 3), ``seq_depth`` uint16 (N_s, N, H, W), ``seq_normals`` int8
(N_s, N, H, W, 3), ``seq_mask`` bool (N_s, N, H, W), ``seq_verts`` float32 (N_s, N, V, 3),
``seq_time`` float32 (N_s, N) (simulated seconds from the grasp's start) and ``seq_held`` bool
(N_s, N) (the gripper holds the cloth), all seen by the sample's one camera
(``intrinsics``, ``world_to_camera``).

A sharded run (``--shard K/N``) writes the same layout for its contiguous index range into
``DIR/<split>/shard-K-of-N/``; :func:`sft.data.load_split` stitches the shards together.

Crash safety: the arrays are preallocated; a sample's fields are written and flushed before its
``done`` byte is set and flushed, so an interrupted run loses at most the samples in flight and a
re-run redoes exactly the samples whose ``done`` is 0, never duplicating one.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sft.errors import InputError
from sft.io import atomic_write_json

__all__ = ["field_spec", "sequence_fields", "SplitStore", "DATA_FIELDS", "OPTIONAL_FIELDS", "SEQUENCE_FIELDS"]

# Fields that hold data (compared for determinism); `seconds` and `done` are bookkeeping.
DATA_FIELDS = ("rgb", "depth", "normals", "mask", "verts", "intrinsics", "world_to_camera", "steps", "settled")
# Data fields of family and mixed-preset splits only.
OPTIONAL_FIELDS = ("cloth", "num_verts", "depth_scale", "preset")
# Data fields of a split of sequences.
SEQUENCE_FIELDS = ("seq_rgb", "seq_depth", "seq_normals", "seq_mask", "seq_verts", "seq_time", "seq_held")


def sequence_fields(frames: int, height: int, width: int, num_verts: int) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """Per-sample shape and dtype of the fields of a sequence of ``frames`` frames."""
    return {
        "seq_rgb": ((frames, height, width, 3), np.dtype(np.uint8)),
        "seq_depth": ((frames, height, width), np.dtype(np.uint16)),
        "seq_normals": ((frames, height, width, 3), np.dtype(np.int8)),
        "seq_mask": ((frames, height, width), np.dtype(bool)),
        "seq_verts": ((frames, num_verts, 3), np.dtype(np.float32)),
        "seq_time": ((frames,), np.dtype(np.float32)),
        "seq_held": ((frames,), np.dtype(bool)),
    }


def field_spec(height: int, width: int, num_verts: int, *, family: bool = False,
               mixed: bool = False) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """Per-sample shape and dtype of every stored field: a family split (one cloth per sample)
    adds ``cloth``, ``num_verts`` and ``depth_scale``, a split of mixed presets ``preset``."""
    extra: dict = {}
    if family:
        extra["cloth"] = ((6,), np.dtype(np.float64))
        extra["num_verts"] = ((), np.dtype(np.int32))
        extra["depth_scale"] = ((), np.dtype(np.float64))
    if mixed:
        extra["preset"] = ((), np.dtype(np.int8))
    return {**extra, **{
        "rgb": ((height, width, 3), np.dtype(np.uint8)),
        "depth": ((height, width), np.dtype(np.uint16)),
        "normals": ((height, width, 3), np.dtype(np.int8)),
        "mask": ((height, width), np.dtype(bool)),
        "verts": ((num_verts, 3), np.dtype(np.float32)),
        "intrinsics": ((3, 3), np.dtype(np.float32)),
        "world_to_camera": ((4, 4), np.dtype(np.float32)),
        "steps": ((), np.dtype(np.int32)),
        "settled": ((), np.dtype(bool)),
        "seconds": ((), np.dtype(np.float32)),
        "done": ((), np.dtype(np.uint8)),
    }}


@dataclass
class SplitStore:
    """Read-write memory maps of one split folder (or one shard of it)."""

    folder: Path
    arrays: dict[str, np.memmap]
    start: int  # global index of the first sample stored here

    @classmethod
    def create(cls, folder: Path, *, count: int, start: int, spec: dict, meta: dict) -> SplitStore:
        folder.mkdir(parents=True, exist_ok=True)
        atomic_write_json(folder / "meta.json", meta)
        arrays = {}
        for name, (shape, dtype) in spec.items():
            path = folder / f"{name}.npy"
            # Preallocate: a sparse file of zeros, so `done` starts all 0.
            tmp = folder / f".{name}.npy.tmp"
            np.lib.format.open_memmap(tmp, mode="w+", dtype=dtype, shape=(count,) + tuple(shape)).flush()
            tmp.replace(path)
            arrays[name] = np.load(path, mmap_mode="r+")
        return cls(folder, arrays, start)

    @classmethod
    def open(cls, folder: Path, *, spec: dict, count: int, start: int) -> SplitStore:
        arrays = {}
        for name, (shape, dtype) in spec.items():
            path = folder / f"{name}.npy"
            arr = np.load(path, mmap_mode="r+")
            if arr.shape != (count,) + tuple(shape) or arr.dtype != dtype:
                raise InputError(f"{path}: expected {dtype} {(count,) + tuple(shape)}, found {arr.dtype} {arr.shape}")
            arrays[name] = arr
        return cls(folder, arrays, start)

    @property
    def count(self) -> int:
        return int(self.arrays["done"].shape[0])

    def missing(self) -> list[int]:
        """Global indices of the samples not yet on disk."""
        return [self.start + int(i) for i in np.flatnonzero(self.arrays["done"] == 0)]

    def write(self, index: int, sample: dict[str, np.ndarray]) -> None:
        """Store one sample (global ``index``): data first, then its done flag."""
        local = index - self.start
        for name, value in sample.items():
            self.arrays[name][local] = value
        for name in sample:
            self.arrays[name].flush()
        self.arrays["done"][local] = 1
        self.arrays["done"].flush()

    def read_meta(self) -> dict:
        return json.loads((self.folder / "meta.json").read_text())

    def write_meta(self, meta: dict) -> None:
        atomic_write_json(self.folder / "meta.json", meta)
