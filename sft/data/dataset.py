"""Reading a generated split: memory-mapped arrays, a torch ``Dataset``, and single-sample export."""

from __future__ import annotations

import os
import tokenize
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import torch

from sft.camera import Camera
from sft.errors import InputError
from sft.io import read_json
from sft.observation import Observation, fill_depth_holes
from sft.template import Template

__all__ = ["SplitData", "load_split", "ClothDataset", "export_sample", "export_sequence"]


@dataclass(frozen=True)
class SplitData:
    """A split as read-only memory maps (shards stitched in index order).

    Attributes:
        folder: the split folder.
        meta: its ``meta.json`` (of the first shard when sharded, with ``shards`` listing them all).
        arrays: ``{field: [memmap per part]}``; use :meth:`field` or :meth:`__getitem__`.
        template: the template stored beside the data (of a family split: a 4 x 6 stand-in; each
            sample's own cloth is :meth:`template_at`).
    """

    folder: Path
    meta: dict
    parts: tuple[dict[str, np.ndarray], ...]
    template: Template

    def __len__(self) -> int:
        return sum(len(p["done"]) for p in self.parts)

    def _locate(self, index: int) -> tuple[dict[str, np.ndarray], int]:
        if not -len(self) <= index < len(self):
            raise IndexError(f"sample {index} out of range for a split of {len(self)}")
        index %= len(self)
        for part in self.parts:
            if index < len(part["done"]):
                return part, index
            index -= len(part["done"])
        raise IndexError(index)  # unreachable

    def field(self, name: str) -> np.ndarray:
        """One field over the whole split (concatenated; a copy when sharded)."""
        if name not in self.parts[0]:
            raise KeyError(f"no field {name!r}; fields: {sorted(self.parts[0])}")
        return self.parts[0][name] if len(self.parts) == 1 else np.concatenate([p[name] for p in self.parts])

    def __getitem__(self, index: int) -> dict[str, np.ndarray]:
        part, local = self._locate(index)
        return {name: arr[local] for name, arr in part.items()}

    @property
    def is_family(self) -> bool:
        """Whether each sample has its own cloth (a split made with ``family``)."""
        return "cloth" in self.parts[0]

    def cloth(self, index: int):
        """The :class:`sft.family.ClothSpec` of sample ``index`` (family splits only)."""
        from sft.family import ClothSpec

        if not self.is_family:
            raise InputError(f"{self.folder}: not a family split; every sample uses split.template")
        return ClothSpec.from_array(np.array(self[index]["cloth"]))

    def template_at(self, index: int) -> Template:
        """The template of sample ``index``: its own cloth in a family split, else :attr:`template`."""
        return self.cloth(index).template() if self.is_family else self.template

    def depth_scale(self, index: int) -> float:
        """Depth counts per unit of sample ``index``."""
        if "depth_scale" in self.parts[0]:
            return float(self[index]["depth_scale"])
        return float(self.meta["depth_scale"])

    def camera(self, index: int) -> Camera:
        return self._camera(self[index])

    def _camera(self, s: dict, prefix: str = "") -> Camera:
        h, w = self.meta["image_size"]
        return Camera(torch.from_numpy(np.array(s[prefix + "intrinsics"])),
                      torch.from_numpy(np.array(s[prefix + "world_to_camera"])), width=w, height=h)

    def _observation(self, index: int, prefix: str = "") -> Observation:
        """Sample ``index``'s observation from the fields named ``prefix + rgb``, ``... depth`` etc."""
        s = self[index]
        rgb = torch.from_numpy(np.array(s[prefix + "rgb"])).permute(2, 0, 1).float() / 255.0
        normals = _decode_normals(np.array(s[prefix + "normals"]))
        mask = torch.from_numpy(np.array(s[prefix + "mask"]))[None]
        scale = self.depth_scale(index)
        depth = torch.from_numpy(np.array(s[prefix + "depth"]).astype(np.float32) / scale)[None]
        return Observation(rgb=rgb, depth=depth, normals=normals, mask=mask, camera=self._camera(s, prefix),
                           depth_scale=scale)

    def _verts(self, index: int, prefix: str = "") -> torch.Tensor:
        s = self[index]
        verts = np.array(s[prefix + "verts"])
        if "num_verts" in s:
            verts = verts[: int(s["num_verts"])]
        return torch.from_numpy(verts)

    def observation(self, index: int) -> Observation:
        """Sample ``index`` as an :class:`~sft.Observation` (channels first, float)."""
        return self._observation(index)

    def verts(self, index: int) -> torch.Tensor:
        """(V, 3) ground-truth vertices of sample ``index`` (its own V in a family split)."""
        return self._verts(index)

    @property
    def has_sensor(self) -> bool:
        """Whether the samples were also seen by the simulated depth camera (``sft generate --sensor``)."""
        return "sensor_ok" in self.parts[0]

    def _require_sensor(self) -> None:
        if not self.has_sensor:
            raise InputError(f"{self.folder}: made without --sensor; it holds exact observations only")

    def sensor_observation(self, index: int) -> Observation | None:
        """Sample ``index`` as the simulated depth camera gave it, prepared as ``sft fit`` prepares
        a camera's files (the table frame the preparation found); None when the preparation found
        no cloth in that frame.

        Raises:
            InputError: the split was made without ``--sensor``.
        """
        self._require_sensor()
        return self._observation(index, "sensor_") if bool(self[index]["sensor_ok"]) else None

    def sensor_verts(self, index: int) -> torch.Tensor:
        """(V, 3) true vertices of sample ``index`` in its sensor observation's frame.

        Raises:
            InputError: the split was made without ``--sensor``.
        """
        self._require_sensor()
        return self._verts(index, "sensor_")

    def sensor_split(self) -> SplitData:
        """The split as the simulated depth camera saw it: the same samples, each read from its
        prepared sensor observation (``observation``, ``verts``, :class:`ClothDataset` items and
        ``done`` all follow; a sample whose preparation found no cloth reads as not made), so
        training and benchmarks take it as any split (``sft train --sensor-data``).

        Raises:
            InputError: the split was made without ``--sensor``.
        """
        self._require_sensor()
        parts = []
        for part in self.parts:
            view = {k: v for k, v in part.items() if not k.startswith("sensor_")}
            for name in ("rgb", "depth", "normals", "mask", "verts", "intrinsics", "world_to_camera"):
                view[name] = part[f"sensor_{name}"]
            view["done"] = (np.asarray(part["done"]) != 0) & np.asarray(part["sensor_ok"])
            parts.append(view)
        return SplitData(folder=self.folder, meta={**self.meta, "view": "sensor"}, parts=tuple(parts), template=self.template)

    # ------------------------------------------------------------------ sequences
    @property
    def is_sequence(self) -> bool:
        """Whether each sample holds a sequence of frames (``sft generate --sequence``)."""
        return "seq_verts" in self.parts[0]

    @property
    def num_frames(self) -> int:
        """Frames per sequence (0 in a split without sequences)."""
        return int(self.parts[0]["seq_verts"].shape[1]) if self.is_sequence else 0

    def _require_sequence(self, index: int, frame: int | None = None) -> None:
        if not self.is_sequence:
            raise InputError(f"{self.folder}: made without --sequence; its samples are single frames")
        if frame is not None and not -self.num_frames <= frame < self.num_frames:
            raise IndexError(f"frame {frame} out of range for sequences of {self.num_frames} frames")

    def frame_observation(self, index: int, frame: int) -> Observation:
        """Frame ``frame`` of sample ``index``'s sequence as an :class:`~sft.Observation` (the
        sample's camera).

        Raises:
            InputError: a split without sequences.
        """
        self._require_sequence(index, frame)
        return self.frame_split()._observation(index * self.num_frames + frame % self.num_frames)

    def frame_verts(self, index: int, frame: int) -> torch.Tensor:
        """(V, 3) true vertices of frame ``frame`` of sample ``index``."""
        self._require_sequence(index, frame)
        return self.frame_split()._verts(index * self.num_frames + frame % self.num_frames)

    def sequence_verts(self, index: int) -> torch.Tensor:
        """(T, V, 3) true vertices of every frame of sample ``index``'s sequence."""
        self._require_sequence(index)
        part, local = self._locate(index)
        verts = np.array(part["seq_verts"][local])
        if "num_verts" in part:
            verts = verts[:, : int(part["num_verts"][local])]
        return torch.from_numpy(verts)

    def sequence(self, index: int) -> list[Observation]:
        """Every frame of sample ``index``'s sequence, in order, as observations."""
        self._require_sequence(index)
        return [self.frame_observation(index, k) for k in range(self.num_frames)]

    def frame_split(self) -> SplitData:
        """The split with every frame of every sequence as a sample (sample ``i * T + k`` is frame
        ``k`` of sequence ``i``; ``observation``, ``verts``, :class:`ClothDataset` items and
        ``done`` all follow), so that training and benchmarks take the frames as any split.

        Raises:
            InputError: a split without sequences.
        """
        if self.meta.get("view") == "frames":
            return self
        self._require_sequence(0)
        return self._frames

    @cached_property
    def _frames(self) -> SplitData:
        t = self.num_frames
        framed = ("rgb", "depth", "normals", "mask", "verts")
        parts = []
        for part in self.parts:
            view = {}
            for name, arr in part.items():
                if name.startswith("seq_") or name in framed:
                    continue
                view[name] = np.repeat(np.asarray(arr), t, axis=0)  # per-sample fields: small
            for name in framed:
                arr = part[f"seq_{name}"]
                view[name] = arr.reshape((arr.shape[0] * t,) + arr.shape[2:])
            view["frame_time"] = np.asarray(part["seq_time"]).reshape(-1)
            view["frame_held"] = np.asarray(part["seq_held"]).reshape(-1)
            parts.append(view)
        return SplitData(folder=self.folder, meta={**self.meta, "view": "frames"}, parts=tuple(parts), template=self.template)

    @property
    def name(self) -> str:
        """The folder, with `` [sensor]`` for :meth:`sensor_split`'s view, `` [frames]`` for
        :meth:`frame_split`'s."""
        view = self.meta.get("view")
        return str(self.folder) + (f" [{view}]" if view in ("sensor", "frames") else "")


def _decode_normals(n8: np.ndarray) -> torch.Tensor:
    n = torch.from_numpy(n8.astype(np.float32) / 127.0)
    norm = n.norm(dim=-1, keepdim=True)
    return torch.where(norm > 0.5, n / norm.clamp(min=1e-6), torch.zeros_like(n)).permute(2, 0, 1).contiguous()


# What np.load raises on a corrupt or truncated file (TokenError: a header cut inside a string).
_NPY_ERRORS = (ValueError, OSError, EOFError, OverflowError, MemoryError, tokenize.TokenError)


def _open_part(folder: Path) -> tuple[dict, dict[str, np.ndarray]]:
    path = folder / "meta.json"
    meta = read_json(path)
    if not isinstance(meta, dict):
        raise InputError(f"{path}: expected a JSON object, got {type(meta).__name__}")
    arrays = {}
    for p in sorted(folder.glob("*.npy")):
        try:
            arrays[p.stem] = np.load(p, mmap_mode="r")
        except _NPY_ERRORS as exc:
            raise InputError(f"{p}: cannot read ({exc})") from None
    done = arrays.get("done")
    if done is None or done.ndim != 1 or done.dtype.kind not in "biu":
        found = "no file" if done is None else f"{done.dtype} {done.shape}"
        raise InputError(f"{folder / 'done.npy'}: expected a 1-D integer array, one flag per sample; got {found}")
    bad = [f"{name}.npy {a.shape}" for name, a in arrays.items() if a.ndim == 0 or len(a) != len(done)]
    if bad:
        raise InputError(f"{folder}: every array must hold the {len(done)} samples of done.npy; got {', '.join(bad)}")
    return meta, arrays


def load_split(folder: str | os.PathLike, *, allow_incomplete: bool = False) -> SplitData:
    """Open a split folder written by ``sft generate`` (``DIR/<split>``), sharded or not.

    Raises:
        InputError: not a split folder, shards missing, or samples not yet made (unless
            ``allow_incomplete``, in which case unfinished samples read as zeros; check ``done``).
    """
    folder = Path(folder)
    if (folder / "meta.json").is_file():
        metas_parts = [_open_part(folder)]
    else:
        shards = sorted(folder.glob("shard-*-of-*"), key=lambda p: int(p.name.split("-")[1]))
        if not folder.is_dir() or not shards:
            raise InputError(f"{folder}: not a dataset split (no meta.json and no shard-K-of-N folders)")
        metas_parts = [_open_part(s) for s in shards]
        for shard, (m, _) in zip(shards, metas_parts):
            info = m.get("shard")
            if not (isinstance(info, dict) and all(type(info.get(k)) is int for k in ("index", "of"))):
                raise InputError(f"{shard / 'meta.json'}: 'shard' must be {{\"index\": K, \"of\": N, ...}}, got {info!r}")
        total = {m["shard"]["of"] for m, _ in metas_parts}
        if len(total) != 1 or len(metas_parts) != next(iter(total)):
            found = [m["shard"]["index"] for m, _ in metas_parts]
            raise InputError(f"{folder}: expected {sorted(total)} shards, found shards {found}")
    meta = dict(metas_parts[0][0])
    if len(metas_parts) > 1:
        meta["shards"] = [m["shard"] for m, _ in metas_parts]
    parts = tuple(a for _, a in metas_parts)
    missing = sum(int((p["done"] == 0).sum()) for p in parts)
    if missing and not allow_incomplete:
        raise InputError(f"{folder}: {missing} samples are not made yet; run the same `sft generate` command to finish")
    template_dir = folder if (folder / "template.obj").is_file() else Path(sorted(folder.glob("shard-*"))[0])
    template = Template.load(template_dir / "template.obj")
    return SplitData(folder=folder, meta=meta, parts=parts, template=template)


class ClothDataset(torch.utils.data.Dataset):
    """Training pairs from a split: images as float tensors, channels first, and the true vertices.

    Each item: ``rgb`` (3, H, W) in [0, 1], ``depth`` (1, H, W), ``normals`` (3, H, W), ``mask``
    (1, H, W) bool, ``verts`` (V, 3), ``intrinsics`` (3, 3), ``world_to_camera`` (4, 4), ``index``.
    A family split's items add ``cloth`` (6,) (the :class:`sft.family.ClothSpec` row) and
    ``num_verts``; their ``verts`` stay zero-padded to the family's largest cloth so they batch.
    Depth holes inside the mask (a sensor view's) are filled, and their normals computed, as
    prediction fills them (:func:`sft.observation.fill_depth_holes`), so that a network is trained
    on what it will be given. Arrays stay memory-mapped, so workers of a ``DataLoader`` share the
    page cache.
    """

    def __init__(self, folder: str | os.PathLike | SplitData):
        self.split = folder if isinstance(folder, SplitData) else load_split(folder)

    def __len__(self) -> int:
        return len(self.split)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        s = self.split[index]
        item = {
            "rgb": torch.from_numpy(np.array(s["rgb"])).permute(2, 0, 1).float() / 255.0,
            "depth": torch.from_numpy(np.array(s["depth"]).astype(np.float32) / self.split.depth_scale(index))[None],
            "normals": _decode_normals(np.array(s["normals"])),
            "mask": torch.from_numpy(np.array(s["mask"]))[None],
            "verts": torch.from_numpy(np.array(s["verts"])),
            "intrinsics": torch.from_numpy(np.array(s["intrinsics"])),
            "world_to_camera": torch.from_numpy(np.array(s["world_to_camera"])),
            "index": torch.tensor(index),
        }
        if bool((item["mask"] & (item["depth"] <= 0)).any()):
            h, w = item["depth"].shape[-2:]
            obs = fill_depth_holes(Observation(rgb=item["rgb"], depth=item["depth"], normals=item["normals"], mask=item["mask"],
                                               camera=Camera(item["intrinsics"].float(), None, width=w, height=h)))
            item["depth"], item["normals"] = obs.depth, obs.normals
        if self.split.is_family:
            item["cloth"] = torch.from_numpy(np.array(s["cloth"]))
            item["num_verts"] = torch.tensor(int(s["num_verts"]))
        return item


def _made_sample(folder: str | os.PathLike, index: int) -> SplitData:
    """The split in ``folder``, checked to hold sample ``index`` (negative counts from the end) made.

    Raises:
        InputError: ``index`` out of range, or the sample not made yet.
    """
    split = load_split(folder, allow_incomplete=True)
    if not -len(split) <= index < len(split):
        raise InputError(f"{folder}: sample {index} out of range (the split has {len(split)})")
    if not split[index]["done"]:
        raise InputError(f"{folder}: sample {index} is not made yet")
    return split


def export_sample(folder: str | os.PathLike, index: int, out: str | os.PathLike, *, overwrite: bool = False) -> Path:
    """Write sample ``index`` of a split as an observation folder plus ``gt_mesh.obj``."""
    from sft.render.observe import OBSERVATION_FILES

    out = Path(out)
    if not overwrite and any((out / name).exists() for name in OBSERVATION_FILES + ("gt_mesh.obj",)):
        raise InputError(f"{out}: already holds an observation; pass --overwrite to replace it")
    split = _made_sample(folder, index)
    split.observation(index).save(out)
    split.template_at(index).save(out / "gt_mesh.obj", verts=split.verts(index))
    return out


def export_sequence(folder: str | os.PathLike, index: int, out: str | os.PathLike, *, sensor=None,
                    overwrite: bool = False) -> Path:
    """Write sample ``index``'s sequence (a split made with ``--sequence``) as numbered frame
    folders ``out/frame_0000/``, ... for ``sft track``.

    Args:
        sensor: None: each frame an observation folder with ``gt_mesh.obj``. A
            :class:`~sft.data.sensor.SensorProtocol`: each frame a camera's files as the simulated
            sensor gives them (``rgb.png``, 16-bit ``depth.png``, ``intrinsics.json``; the truth in
            ``truth.json`` and ``labels.png``, :func:`sft.rgbd.sensor.save_sensor_view`), seen by
            one fixed camera at the sensor's resolution (the sample's pose,
            :func:`~sft.data.sensor.sensor_camera`), with one table and one box for the whole
            sequence (the box clear of everywhere the cloth goes) and the sensor's noise drawn
            anew for every frame.

    Raises:
        InputError: not a split of sequences, ``index`` out of range or not made yet, ``out``
            holding frames already (without ``overwrite``).
    """
    from sft.data.sensor import SensorProtocol, sensor_camera
    from sft.rgbd.sensor import SensorModel, render_sensor_view, save_sensor_view
    from sft.rgbd.sensor_scene import DISTRACTOR_SIZE, TABLE_DEPTH, TABLE_FACTOR, place_distractor

    out = Path(out)
    if not overwrite and out.is_dir() and any(p.name.startswith("frame_") for p in out.iterdir()):
        raise InputError(f"{out}: already holds frames; pass --overwrite to replace them")
    if sensor is not None and not isinstance(sensor, SensorProtocol):
        raise InputError(f"sensor must be a SensorProtocol or None, got {type(sensor).__name__}")
    split = _made_sample(folder, index)
    if not split.is_sequence:
        raise InputError(f"{folder}: not a split of sequences (made without --sequence)")
    index = index % len(split)
    template = split.template_at(index)
    verts = split.sequence_verts(index)
    frames = [out / f"frame_{k:04d}" for k in range(split.num_frames)]
    if sensor is None:
        for k, frame in enumerate(frames):
            split.frame_observation(index, k).save(frame)
            template.save(frame / "gt_mesh.obj", verts=verts[k])
        return out
    camera = sensor_camera(split.frame_observation(index, 0).camera, sensor.width, sensor.height)
    model = SensorModel() if sensor.noise else SensorModel(noise_at_1m=0.0, grazing_cos=0.0, flying_pixels=0.0,
                                                           missing=0.0, rgb_noise=0.0)
    lo, hi = verts.reshape(-1, 3).min(0).values.numpy(), verts.reshape(-1, 3).max(0).values.numpy()
    side = TABLE_FACTOR * float(max(hi[0] - lo[0], hi[1] - lo[1], template.shorter_side))
    centre = 0.5 * (lo[:2] + hi[:2])
    scene = {"table_size": (side, side), "table_centre": tuple(centre)}
    position = None
    if sensor.distractor:  # clear of where the cloth goes over the whole sequence
        position = tuple(place_distractor(np.random.default_rng(index), lo, hi, centre, np.array([side, side]),
                                          np.asarray(DISTRACTOR_SIZE, np.float64), -TABLE_DEPTH,
                                          camera.intrinsics[0].double().numpy(), camera.world_to_camera[0].double().numpy(),
                                          camera.width, camera.height))
    for k, frame in enumerate(frames):
        view = render_sensor_view(template, verts[k], camera, metres_per_unit=sensor.metres_per_unit, sensor=model,
                                  distractor=sensor.distractor, distractor_position=position,
                                  seed=index * 10007 + k, **scene)
        save_sensor_view(view, frame, overwrite=True)
    return out
