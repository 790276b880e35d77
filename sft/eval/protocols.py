"""Named benchmark settings: which data, made how, and how many samples.

``sft bench --protocol NAME`` makes the protocol's data deterministically when it is missing (the
``test`` split of its seed, so every machine benchmarks the same bytes) and runs the methods on it.
"""

from __future__ import annotations

from sft.errors import InputError

import os
from dataclasses import asdict, dataclass
from pathlib import Path

__all__ = ["Protocol", "PROTOCOLS", "get_protocol", "protocol_data"]


@dataclass(frozen=True)
class Protocol:
    """Attributes: the ``sft generate`` settings of the benchmark split, and a description."""

    name: str
    description: str
    count: int
    preset: str = "paper"
    texture: str = "textured"
    seed: int = 0
    split: str = "test"
    image_size: int = 128

    def to_dict(self) -> dict:
        return asdict(self)


PROTOCOLS = {
    p.name: p
    for p in (
        Protocol("paper", "the report's setting: 4 x 6 textured cloth, Bezier and random-step grasps, 1000 test samples", 1000),
        Protocol("folds", "harder states: larger lifts and multi-grasp sequences with flips and overlapping layers", 1000, preset="folds"),
        Protocol("plain", "the paper setting with a plain (textureless) cloth: where texture matching fails", 1000, texture="plain"),
    )
}


def get_protocol(name: str) -> Protocol:
    if name not in PROTOCOLS:
        raise InputError(f"unknown protocol {name!r}; available: {', '.join(PROTOCOLS)}")
    return PROTOCOLS[name]


def protocol_data(protocol: Protocol, root: str | os.PathLike | None = None, *, limit: int | None = None,
                  workers: int | None = None, progress: bool = True) -> Path:
    """The split folder of ``protocol`` under ``root`` (default ``$SFT_DATA`` or ``~/.cache/sft``).

    Samples are made when missing, only the first ``limit`` of them when given: sample ``i`` does
    not depend on how many others exist, so a later, longer benchmark extends the same split.
    """
    from sft.data import generate_split

    root = Path(root or os.environ.get("SFT_DATA") or Path.home() / ".cache" / "sft") / f"bench-{protocol.name}"
    generate_split(root, split=protocol.split, count=protocol.count, preset=protocol.preset, texture=protocol.texture,
                   seed=protocol.seed, image_size=(protocol.image_size, protocol.image_size), workers=workers,
                   progress=progress, limit=limit)
    return root / protocol.split
