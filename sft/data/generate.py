"""Dataset generation: simulate, frame, render and store samples (what `sft generate` does).

Sample ``i`` of split ``s`` with seed ``S`` draws everything from
``SeedSequence(S, spawn_key=(split_id(s), i))``: one child stream for the simulator, one for the
camera. It therefore does not depend on the worker count, the order samples finish in, the shard it
falls in or on which other samples were made, so the same seed gives the same bytes, and the
``test`` split for a seed is a fixed benchmark set.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import platform
import shutil
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from sft.data.quality import sample_quality, summarize_quality
from sft.render.cameras import CameraSampling, sample_camera
from sft.data.storage import SplitStore, field_spec, sequence_fields
from sft.errors import InputError
from sft.template import Template
from sft.texture import TEXTURE_KINDS, rgb_to_uint8

__all__ = ["SPLITS", "generate_split", "split_folder", "parse_shard", "parse_preset_mix", "quality_report"]

SPLITS = {"train": 0, "val": 1, "test": 2}
FORMAT_VERSION = 1
# Keys of meta.json that describe how the data was made: a re-run must match them to resume.
_SETTING_KEYS = (
    "format_version", "split", "count", "preset", "texture", "seed", "image_size", "template",
    "sim_settings", "camera_sampling", "depth_scale", "shard", "family", "sequence",
)


def parse_shard(text: str | None) -> tuple[int, int] | None:
    """``'K/N'`` -> (K, N) with 0 <= K < N."""
    if text is None:
        return None
    try:
        k, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise InputError(f"shard must look like K/N (e.g. 0/4), got {text!r}") from None
    if n < 1 or not 0 <= k < n:
        raise InputError(f"shard K/N needs 0 <= K < N, got {text!r}")
    return k, n


def split_folder(out: str | os.PathLike, split: str, shard: tuple[int, int] | None = None) -> Path:
    folder = Path(out) / split
    return folder if shard is None else folder / f"shard-{shard[0]}-of-{shard[1]}"


def _shard_range(count: int, shard: tuple[int, int] | None) -> tuple[int, int]:
    if shard is None:
        return 0, count
    k, n = shard
    return k * count // n, (k + 1) * count // n


def _depth_scale(template: Template) -> float:
    """Depth counts per template unit: 1/4000 of the shorter side per count (0.001 units for the
    4-unit cloth, 65 shorter sides of range)."""
    return 4000.0 / template.shorter_side


# ------------------------------------------------------------------------- one sample
def sample_seed_sequences(seed: int, split_id: int, index: int) -> tuple[np.random.SeedSequence, np.random.SeedSequence]:
    """The simulator's and the camera's random streams of sample ``index`` of split ``split_id``
    (:data:`SPLITS`) for dataset seed ``seed``."""
    sim_seq, cam_seq = np.random.SeedSequence(seed, spawn_key=(split_id, index)).spawn(2)
    return sim_seq, cam_seq


class _SampleMaker:
    """Everything a worker needs to make samples; builds its simulator scene once per cloth grid."""

    def __init__(self, template: Template, *, preset: str | dict, seed: int, split: str, image_size: tuple[int, int],
                 sim_settings, camera_sampling: CameraSampling, depth_scale: float, family: dict | None = None,
                 max_verts: int | None = None, sensor: dict | None = None, sequence: dict | None = None):
        from sft.family import ClothFamily

        self.template = template
        self.presets = preset if isinstance(preset, dict) else None
        self.preset = preset if isinstance(preset, str) else None
        self.family = None if family is None else ClothFamily.from_dict(family)
        self.max_verts = template.num_verts if max_verts is None else max_verts
        self.seed = seed
        self.split_id = SPLITS[split]
        self.height, self.width = image_size
        self.camera_sampling = camera_sampling
        self.depth_scale = depth_scale
        self.sim_settings = sim_settings
        self._scenes: dict = {}
        self.texture = template.texture_tensor()
        from sft.data.sensor import SensorSampling

        self.sensor = None if sensor is None else SensorSampling.from_dict(sensor)
        self.sequence = None if sequence is None else (int(sequence["frames"]), float(sequence["fps"]))

    def _scene(self, template: Template):
        from sft.sim import ClothScene

        key = (template.grid_shape, tuple(round(x, 9) for x in template.size))
        if key not in self._scenes:
            if len(self._scenes) >= 8:
                self._scenes.pop(next(iter(self._scenes)))
            self._scenes[key] = ClothScene(template, self.sim_settings)
        return self._scenes[key]

    def __call__(self, index: int) -> tuple[int, dict[str, np.ndarray]]:
        import torch

        from sft.render.raycast import raycast
        from sft.sim import simulate_sample

        start = time.perf_counter()
        sim_seq, cam_seq = sample_seed_sequences(self.seed, self.split_id, index)
        template, texture, preset, extra = self.template, self.texture, self.preset, {}
        if self.family is not None or self.presets is not None:
            # A third stream, for what differs between samples of a mixed split: sim_seq and
            # cam_seq stay the streams they are in a split of one cloth and one preset.
            draw = np.random.default_rng(np.random.SeedSequence(self.seed, spawn_key=(self.split_id, index)).spawn(3)[2])
            if self.family is not None:
                spec = self.family.draw(draw)
                template = spec.template()
                texture = template.texture_tensor()
                extra["cloth"] = spec.to_array()
            if self.presets is not None:
                names = sorted(self.presets)
                k = int(draw.choice(len(names), p=np.array([self.presets[n] for n in names], float)))
                preset = names[k]
                extra["preset"] = np.int8(k)
        result = simulate_sample(template, np.random.default_rng(sim_seq), preset=preset, scene=self._scene(template),
                                 frames=self.sequence)
        # A sequence's one fixed camera frames every frame of it.
        framed = result.verts if self.sequence is None else np.concatenate([result.verts, result.frames.reshape(-1, 3)])
        camera = sample_camera(
            np.random.default_rng(cam_seq), framed, shorter_side=template.shorter_side,
            width=self.width, height=self.height, sampling=self.camera_sampling,
        )
        images = raycast(torch.from_numpy(result.verts), template.faces, camera, uvs=template.uvs, texture=texture)
        # A family's cloths differ in size: each sample's depth counts 1/4000 of its own shorter side.
        depth_scale = self.depth_scale if self.family is None else _depth_scale(template)
        stored = _stored_images(images, depth_scale, f"sample {index}")
        sample = {
            **{name: image[0] for name, image in stored.items()},
            "verts": _padded(result.verts[None], self.max_verts)[0],
            "intrinsics": camera.intrinsics[0].numpy().astype(np.float32),
            "world_to_camera": camera.world_to_camera[0].numpy().astype(np.float32),
            "steps": np.int32(result.steps),
            "settled": np.bool_(result.settled),
            **extra,
        }
        if self.family is not None:
            sample["num_verts"] = np.int32(template.num_verts)
            sample["depth_scale"] = np.float64(depth_scale)
        if self.sequence is not None:
            sample.update(_sequence_fields(result, template, texture, camera, depth_scale, self.max_verts, index))
        if self.sensor is not None:
            from sft.data.sensor import sensor_sample

            # a fourth stream: the other three (and so the cloth and its exact render) stay as without it
            rng = np.random.default_rng(np.random.SeedSequence(self.seed, spawn_key=(self.split_id, index)).spawn(4)[3])
            sample.update(sensor_sample(template, result.verts, camera, rng, self.sensor, size=(self.height, self.width),
                                        depth_scale=depth_scale, num_verts=self.max_verts, seed=index))
        sample["seconds"] = np.float32(time.perf_counter() - start)
        return index, sample


def _sequence_fields(result, template: Template, texture, camera, depth_scale: float, max_verts: int,
                     index: int) -> dict[str, np.ndarray]:
    """The ``seq_*`` fields of one sample: every frame rendered exactly with the sample's camera."""
    import torch

    from sft.render.raycast import raycast

    images = raycast(torch.from_numpy(result.frames), template.faces, camera, uvs=template.uvs, texture=texture)
    stored = _stored_images(images, depth_scale, f"sample {index}, a frame")
    return {
        **{f"seq_{name}": image for name, image in stored.items()},
        "seq_verts": _padded(result.frames, max_verts),
        "seq_time": result.frame_times.astype(np.float32),
        "seq_held": result.frame_held.astype(bool),
    }


def _stored_images(images, depth_scale: float, what: str) -> dict[str, np.ndarray]:
    """B exact renders as stored: ``rgb`` uint8 (B, H, W, 3), ``depth`` uint16 (B, H, W) in counts of
    ``1 / depth_scale``, ``normals`` int8 (B, H, W, 3) = round(127 n), ``mask`` bool (B, H, W).

    Raises:
        RuntimeError: a depth beyond 16 bits (``what`` names it).
    """
    depth = images.depth[:, 0].double().numpy() * depth_scale
    if depth.max() > np.iinfo(np.uint16).max:
        raise RuntimeError(f"{what}: depth overflows 16 bits at depth_scale {depth_scale}")
    return {
        "rgb": np.stack([rgb_to_uint8(x) for x in images.rgb]),
        "depth": np.round(depth).astype(np.uint16),
        "normals": np.round(images.normals.permute(0, 2, 3, 1).numpy() * 127.0).astype(np.int8),
        "mask": images.mask[:, 0].numpy(),
    }


def _padded(verts: np.ndarray, max_verts: int) -> np.ndarray:
    """(B, V, 3) vertices zero-padded to (B, max_verts, 3) float32 (a family's largest cloth)."""
    out = np.zeros((len(verts), max_verts, 3), np.float32)
    out[:, : verts.shape[1]] = verts
    return out


_WORKER: _SampleMaker | None = None


def _init_worker(kwargs: dict) -> None:
    global _WORKER
    import torch

    torch.set_num_threads(1)
    _WORKER = _SampleMaker(**kwargs)


def _work(index: int):
    return _WORKER(index)


# ------------------------------------------------------------------------- a split
def _mujoco_version() -> str:
    import mujoco

    return mujoco.__version__


def _versions() -> dict[str, str]:
    from sft.versions import library_versions

    return {**library_versions(), "mujoco": _mujoco_version(), "platform": platform.platform()}


def generate_split(
    out: str | os.PathLike,
    *,
    split: str = "train",
    count: int,
    preset: str = "paper",
    texture: str = "textured",
    seed: int = 0,
    workers: int | None = None,
    shard: tuple[int, int] | None = None,
    image_size: tuple[int, int] = (128, 128),
    template: Template | None = None,
    sim_settings=None,
    camera_sampling: CameraSampling | None = None,
    overwrite: bool = False,
    progress: bool = True,
    limit: int | None = None,
    family=None,
    sensor=None,
    sequence: tuple[int, float] | None = None,
) -> dict:
    """Make (or resume) one split of a dataset under ``out/<split>``; returns its ``meta.json``.

    Args:
        out: dataset root; the split goes to ``out/<split>`` (``out/<split>/shard-K-of-N`` with a shard).
        split: {'train', 'val', 'test'}.
        count: samples in the whole split (a shard makes its contiguous part of them).
        preset: simulator preset, a key of ``sft.sim.PRESETS`` ({paper, folds, crumple}), or a mix: ``{name: probability}``
            or its text form ``'paper:0.4,folds:0.3,crumple:0.3'`` (each sample draws one; the
            ``preset`` field stores its index in the sorted names).
        texture: a kind of ``sft.texture.TEXTURE_KINDS``: the cloth's texture in every sample
            (without ``family``).
        seed: the dataset seed.
        workers: processes (default: all cores); 1 runs in this process.
        shard: (K, N) to make only the K-th of N parts.
        image_size: (height, width).
        template: a grid template (default: the 4 x 6 cloth); its texture is replaced per ``texture``.
        sim_settings: ``sft.sim.SimSettings`` (default: the tuned defaults).
        camera_sampling: :class:`~sft.render.cameras.CameraSampling`.
        overwrite: replace a dataset made with other settings instead of refusing.
        progress: show a progress bar.
        limit: make only the samples with index < ``limit`` for now (the split keeps its ``count``;
            a later run without ``limit`` makes the rest). Benchmarks on the first N samples use it.
        family: a :class:`sft.family.ClothFamily` (or its dict): each sample draws its own cloth
            (size, grid, texture), stored in the ``cloth``, ``num_verts`` and ``depth_scale``
            fields; ``verts`` is padded with zeros to the family's largest cloth. ``template``
            and ``texture`` are then unused.
        sensor: a :class:`sft.data.sensor.SensorSampling` (or its dict): each sample is also seen
            by a simulated depth camera and prepared as ``sft fit`` prepares a camera's files, into
            the ``sensor_*`` fields (:meth:`sft.data.SplitData.sensor_observation`); square images
            of at least 64 pixels.
        sequence: ``(N, fps)``: each sample also holds N frames of its manipulation at ``fps``
            frames per second of simulated time, from the grasp's start (the cloth at rest once it
            has settled), rendered exactly with the sample's one camera, which frames them all:
            the ``seq_*`` fields (:meth:`sft.data.SplitData.frame_observation`). The single-frame
            fields hold the settled cloth as without it (its camera frames the whole sequence).
    """
    from sft.sim import PRESETS, SimSettings

    if split not in SPLITS:
        raise InputError(f"split must be one of {list(SPLITS)}, got {split!r}")
    preset = parse_preset_mix(preset, PRESETS)
    if texture not in TEXTURE_KINDS:
        raise InputError(f"texture must be one of {list(TEXTURE_KINDS)}, got {texture!r}")
    if int(count) != count or count <= 0:
        raise InputError(f"count must be a positive integer, got {count}")
    if workers is not None and workers < 1:
        raise InputError(f"workers must be >= 1, got {workers}")
    height, width = (int(x) for x in image_size)
    if height < 8 or width < 8:
        raise InputError(f"image size must be at least 8 x 8, got {height} x {width}")
    if sensor is not None:
        from sft.data.sensor import SensorSampling

        sensor = sensor if isinstance(sensor, SensorSampling) else SensorSampling.from_dict(sensor)
        if height != width or height < 64:
            raise InputError(f"--sensor needs square images of at least 64 x 64 pixels (the preparation's crop), "
                             f"got {height} x {width}")
    if sequence is not None:
        n, fps = sequence
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 2 <= n <= 1000:
            raise InputError(f"a sequence needs 2 to 1000 frames, got {n!r}")
        if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not 0.1 <= fps <= 1000:
            raise InputError(f"a sequence's frame rate must lie in [0.1, 1000] frames per second, got {fps!r}")
        if sensor is not None:
            raise InputError("--sequence with --sensor is not supported: sequences are rendered exactly")
        sequence = (int(n), float(fps))
    base = Template.grid() if template is None else template
    if base.grid_shape is None:
        raise InputError(f"template {base.name!r} is not a regular grid; the cloth simulator needs one")
    template = base.with_texture(texture)
    if family is not None:
        from sft.family import ClothFamily

        family = family if isinstance(family, ClothFamily) else ClothFamily.from_dict(family)
    sim_settings = SimSettings() if sim_settings is None else sim_settings
    camera_sampling = CameraSampling() if camera_sampling is None else camera_sampling
    # 1/4000 of the shorter side per count: 0.001 units for the 4-unit cloth, 65 units of range.
    depth_scale = 4000.0 / template.shorter_side

    folder = split_folder(out, split, shard)
    start, stop = _shard_range(int(count), shard)
    ny, nx = template.grid_shape
    settings = {
        "format_version": FORMAT_VERSION, "split": split, "count": int(count), "preset": preset, "texture": texture,
        "seed": int(seed), "image_size": [height, width],
        "template": {"name": template.name, "grid_shape": [ny, nx], "size": list(template.size), "num_verts": template.num_verts},
        "sim_settings": asdict(sim_settings), "camera_sampling": camera_sampling.to_dict(), "depth_scale": depth_scale,
        "shard": None if shard is None else {"index": shard[0], "of": shard[1], "start": start, "stop": stop},
    }
    if sensor is not None:
        settings["sensor"] = sensor.to_dict()
    if sequence is not None:
        settings["sequence"] = {"frames": sequence[0], "fps": sequence[1]}
    if family is not None:
        settings["family"] = family.to_dict()
        settings["template"] = None
        settings["texture"] = None
        settings["depth_scale"] = None
    settings = json.loads(json.dumps(settings))  # as meta.json will hold it (tuples become lists)
    max_verts = template.num_verts if family is None else family.max_verts
    spec = field_spec(height, width, max_verts, family=family is not None, mixed=isinstance(preset, dict))
    if sensor is not None:
        from sft.data.sensor import sensor_fields

        spec.update(sensor_fields(height, width, max_verts))
    if sequence is not None:
        spec.update(sequence_fields(sequence[0], height, width, max_verts))
    store = _open_or_create(folder, settings, spec, start, stop, template, overwrite)

    todo = [i for i in store.missing() if limit is None or i < limit]
    made_with, installed = (store.read_meta().get("versions") or {}).get("mujoco"), _mujoco_version()
    if todo and made_with is not None and made_with != installed:
        raise InputError(f"{folder}: its samples were made with MuJoCo {made_with}, and this is MuJoCo "
                         f"{installed}, which simulates them differently: the {len(todo)} samples still to make "
                         f"would not match the others. Install mujoco=={made_with} to finish it, or make it again "
                         f"(`sft generate --overwrite`, or remove the folder)")
    maker_kwargs = dict(template=template, preset=preset, seed=int(seed), split=split, image_size=(height, width),
                        sim_settings=sim_settings, camera_sampling=camera_sampling, depth_scale=depth_scale,
                        family=None if family is None else family.to_dict(), max_verts=max_verts,
                        sensor=None if sensor is None else sensor.to_dict(),
                        sequence=settings.get("sequence"))
    workers = min(workers or os.cpu_count() or 1, max(1, len(todo)))
    wanted = store.count if limit is None else max(0, min(stop, limit) - start)
    _run(store, todo, maker_kwargs, workers, progress, f"{split} {folder.name if shard else ''}".strip(), wanted)
    quality = quality_report(store, template, sim_settings) if family is None else family_quality_report(store, sim_settings)
    meta = {**store.read_meta(), "complete": not store.missing(), "quality": quality}
    store.write_meta(meta)
    return meta


def _open_or_create(folder: Path, settings: dict, spec: dict, start: int, stop: int, template: Template, overwrite: bool) -> SplitStore:
    meta_path = folder / "meta.json"
    if meta_path.is_file():
        old = json.loads(meta_path.read_text())
        diff = [k for k in _SETTING_KEYS if old.get(k) != settings.get(k)]
        if not diff:
            return SplitStore.open(folder, spec=spec, count=stop - start, start=start)
        if not overwrite:
            details = "; ".join(_describe_change(k, old.get(k), settings.get(k)) for k in diff[:3])
            raise InputError(f"{folder}: holds a dataset made with other settings ({details}); pass --overwrite to replace it")
        for name in list(spec) + ["meta.json"]:
            (folder / (name if name.endswith(".json") else f"{name}.npy")).unlink(missing_ok=True)
    elif folder.exists() and any(folder.iterdir()) and not overwrite:
        raise InputError(f"{folder}: exists and is not an sft dataset split; pass --overwrite or choose another --out")
    elif folder.exists() and overwrite:
        shutil.rmtree(folder)
    meta = {**settings, "versions": _versions(), "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "complete": False}
    store = SplitStore.create(folder, count=stop - start, start=start, spec=spec, meta=meta)
    template.save(folder / "template.obj")
    return store


def _describe_change(key: str, old, new) -> str:
    if isinstance(old, dict) and isinstance(new, dict):
        changed = [k for k in sorted(set(old) | set(new)) if old.get(k) != new.get(k)]
        return "; ".join(f"{key}.{k}: {old.get(k)!r} there, {new.get(k)!r} now" for k in changed[:3])
    return f"{key}: {old!r} there, {new!r} now"


def _run(store: SplitStore, todo: list[int], maker_kwargs: dict, workers: int, progress: bool, label: str, wanted: int) -> None:
    from tqdm import tqdm

    bar = tqdm(total=wanted, initial=wanted - len(todo), unit="sample", desc=label, disable=not progress, smoothing=0.1)
    try:
        if workers == 1:
            maker = _SampleMaker(**maker_kwargs)
            for index in todo:
                store.write(*maker(index))
                bar.update()
        else:
            # spawn, not fork: forking a process that already runs OpenMP/torch threads can deadlock.
            ctx = mp.get_context("spawn")
            with ctx.Pool(workers, initializer=_init_worker, initargs=(maker_kwargs,)) as pool:
                for index, sample in pool.imap_unordered(_work, todo, chunksize=1):
                    store.write(index, sample)
                    bar.update()
    except KeyboardInterrupt:
        done = store.count - len(store.missing())
        bar.close()
        raise KeyboardInterrupt(f"interrupted with {done}/{store.count} samples on disk; run the same command again to resume") from None
    bar.close()


def parse_preset_mix(preset, presets) -> str | dict[str, float]:
    """A preset name, or a mix ``{name: probability}`` (also as text ``'paper:0.5,folds:0.5'``),
    checked against ``presets``; a mix of one preset is that preset's name."""
    if isinstance(preset, str) and ("," in preset or ":" in preset):
        mix: dict = {}
        for part in preset.split(","):
            name, _, weight = part.partition(":")
            try:
                mix[name.strip()] = float(weight) if weight else 1.0
            except ValueError:
                raise InputError(f"a preset mix looks like paper:0.5,folds:0.5; got {preset!r}") from None
        preset = mix
    if isinstance(preset, dict):
        unknown = [k for k in preset if k not in presets]
        if unknown or not preset:
            raise InputError(f"preset mix names unknown presets {unknown}; available: {sorted(presets)}")
        weights = np.array(list(preset.values()), float)
        if not (np.isfinite(weights).all() and (weights >= 0).all() and weights.sum() > 0):
            raise InputError(f"preset mix weights must be non-negative with a positive sum, got {preset!r}")
        mix = {k: float(v) / float(weights.sum()) for k, v in sorted(preset.items()) if v > 0}
        return next(iter(mix)) if len(mix) == 1 else mix
    if preset not in presets:
        raise InputError(f"preset must be one of {sorted(presets)} or a mix like paper:0.5,folds:0.5, got {preset!r}")
    return preset


def family_quality_report(store: SplitStore, sim_settings) -> dict:
    """Quality statistics of a family split: each sample against its own cloth."""
    from sft.family import ClothSpec
    from sft.sim import REFERENCE_SIDE

    done = np.flatnonzero(store.arrays["done"] == 1)
    records = []
    for i in done:
        spec = ClothSpec.from_array(store.arrays["cloth"][i])
        t = spec.template()
        radius = float(sim_settings.radius) * t.shorter_side / REFERENCE_SIDE
        rec = sample_quality(store.arrays["verts"][i][: t.num_verts], t, fold_height=3.0 * radius)
        records.append({k: (v / t.shorter_side if k in ("min_z", "mean_displacement") else v) for k, v in rec.items()})
    radius = float(sim_settings.radius) / REFERENCE_SIDE
    report = summarize_quality(records, radius=radius, seconds=np.asarray(store.arrays["seconds"][done]))
    report["lengths"] = "shorter sides"
    report["fraction_settled"] = float(np.asarray(store.arrays["settled"][done]).mean()) if len(done) else 0.0
    return report


def quality_report(store: SplitStore, template: Template, sim_settings) -> dict:
    """Quality statistics over every finished sample of ``store`` (see :mod:`sft.data.quality`)."""
    done = np.flatnonzero(store.arrays["done"] == 1)
    from sft.sim import REFERENCE_SIDE

    # The simulator works at the reference size and scales the result: so does its radius.
    radius = float(sim_settings.radius) * template.shorter_side / REFERENCE_SIDE
    fold_height = 3.0 * radius  # above a double layer lying flat
    records = [sample_quality(store.arrays["verts"][i], template, fold_height=fold_height) for i in done]
    report = summarize_quality(records, radius=radius, seconds=np.asarray(store.arrays["seconds"][done]))
    report["radius"] = radius
    report["fold_height"] = fold_height
    report["fraction_settled"] = float(np.asarray(store.arrays["settled"][done]).mean()) if len(done) else 0.0
    return report
