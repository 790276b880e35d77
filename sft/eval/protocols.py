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
    """The ``sft generate`` settings of a benchmark split, and how the bench shows it to the methods.

    Attributes:
        cloth: a :class:`sft.family.ClothSpec` as a dict: the one cloth of every sample (None: the
            4 x 6 cloth with ``texture``).
        family: a :class:`sft.family.ClothFamily` as a dict: each sample draws its own cloth.
        cameras: a key of :data:`sft.render.cameras.CAMERA_SAMPLINGS`.
        depth_only: the methods see no colour (the observation's ``has_rgb`` is False).
        sensor: a :class:`sft.eval.sensor.SensorProtocol` as a dict: each sample is shown through the
            simulated depth camera and the raw-camera path, and fitted on its exact observation too
            (the results give the ratio of the two errors); None: the exact observation only.
        data: the protocol whose data this one uses (None: its own).
        sequence: ``{"frames": N, "fps": F}``: each sample is a sequence of N frames of its
            manipulation (``sft generate --sequence``), benchmarked by tracking
            (:mod:`sft.eval.track`); None: single frames.
    """

    name: str
    description: str
    count: int
    preset: str = "paper"
    texture: str = "textured"
    seed: int = 0
    split: str = "test"
    image_size: int = 128
    cloth: dict | None = None
    family: dict | None = None
    cameras: str = "report"
    depth_only: bool = False
    sensor: dict | None = None
    data: str | None = None
    sequence: dict | None = None

    def to_dict(self) -> dict:
        """The protocol as JSON types; the settings added after the first three protocols are left
        out at their defaults, so those protocols' records stay as they were."""
        d = asdict(self)
        for key, default in (("cloth", None), ("family", None), ("cameras", "report"), ("depth_only", False),
                             ("sensor", None), ("data", None), ("sequence", None)):
            if d[key] == default:
                del d[key]
        return d


PROTOCOLS = {
    p.name: p
    for p in (
        Protocol("paper", "the report's setting: 4 x 6 textured cloth, Bezier and random-step grasps, 1000 test samples", 1000),
        Protocol("folds", "harder states: larger lifts and multi-grasp sequences with flips and overlapping layers", 1000, preset="folds"),
        Protocol("plain", "the paper setting with a plain (textureless) cloth: where texture matching fails", 1000, texture="plain"),
        Protocol("square", "a user's plain 0.3 x 0.3 towel (21 x 21 vertices), crumpled, seen from above in depth only", 1000,
                 preset="crumple", texture="plain", cloth={"width": 0.3, "height": 0.3, "nx": 21, "ny": 21, "texture": "plain"},
                 cameras="top-down", depth_only=True),
        Protocol("crumple", "the 4 x 6 textured cloth dragged, folded by a corner or an edge, or dropped", 1000, preset="crumple"),
        Protocol("crumple-plain", "the crumple states of the plain 4 x 6 cloth", 1000, preset="crumple", texture="plain"),
        Protocol("aspect", "textured rectangles of aspect 1:1.3 and 1:2.2 (outside the training family), paper grasps", 1000,
                 family={"aspects": [1.3, 2.2], "shorter_verts": [21], "shorter_side": [4.0, 4.0], "textures": ["textured"],
                         "texture_weights": [1.0]}),
        Protocol("sensor", "the paper test samples as a 640 x 480 depth camera sees them (noise, holes, flying pixels, a table "
                 "and a box in view, no mask, no pose), through the raw-camera path; each also fitted exactly", 1000,
                 sensor={"width": 640, "height": 480, "metres_per_unit": 0.1, "noise": True, "distractor": True},
                 data="paper"),
        Protocol("track-paper", "sequences of the paper setting: 40 frames at 10 per second from the grasp through the "
                 "move and release to the settled cloth", 50, sequence={"frames": 40, "fps": 10.0}),
        Protocol("track-folds", "sequences of the folds setting: 40 frames at 10 per second of larger lifts and "
                 "multi-grasp manipulation", 50, preset="folds", sequence={"frames": 40, "fps": 10.0}),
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

    from sft.family import ClothSpec
    from sft.render.cameras import CAMERA_SAMPLINGS

    if protocol.data is not None:  # another protocol's data, seen another way
        protocol = get_protocol(protocol.data)
    root = Path(root or os.environ.get("SFT_DATA") or Path.home() / ".cache" / "sft") / f"bench-{protocol.name}"
    template = None if protocol.cloth is None else ClothSpec.from_dict(protocol.cloth).template()
    texture = protocol.texture if protocol.cloth is None else ClothSpec.from_dict(protocol.cloth).texture
    generate_split(root, split=protocol.split, count=protocol.count, preset=protocol.preset, texture=texture,
                   seed=protocol.seed, image_size=(protocol.image_size, protocol.image_size), workers=workers,
                   progress=progress, limit=limit, template=template, family=protocol.family,
                   camera_sampling=CAMERA_SAMPLINGS[protocol.cameras],
                   sequence=None if protocol.sequence is None else (protocol.sequence["frames"], protocol.sequence["fps"]))
    return root / protocol.split
