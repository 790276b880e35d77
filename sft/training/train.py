"""Training DeformNet on a generated split: validation each epoch, best checkpoint kept, resume
after a crash, optional bf16 autocast and channels_last, and multi-process data parallelism
(PyTorch DDP; launched by ``torchrun``, gloo on CPU, nccl on GPUs).

The settings of a run are one :class:`TrainConfig`; :func:`train_deformnet` takes it with the
paths and the execution options. ``out/`` receives ``last.pt`` (weights, optimizer, epoch, history:
what a resume needs, written atomically every epoch), ``best.pt`` (lowest validation vertex error),
both with the run's settings as ``train_config`` (``TrainConfig.from_dict`` reads them back),
``history.json`` and ``loss_curve.png``.

This module is longer than 400 lines on purpose: the run's settings, the loop and the phases it
calls in order (data, model, one epoch, one evaluation, checkpoints; each a short private
function) are read together, and the settings stay beside the one function that reads them.

    >>> config = TrainConfig(epochs=20, batch_size=16)  # doctest: +SKIP
    >>> train_deformnet("data/train", "runs/small", config)  # doctest: +SKIP
"""

from __future__ import annotations

import math
import numbers
import os
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from sft.camera import Camera
from sft.data.dataset import SplitData
from sft.errors import InputError
from sft.io import atomic_write_json
from sft.learned.checkpoint import load_checkpoint, save_checkpoint, template_signature
from sft.learned.losses import PAPER_DEFORM_WEIGHTS, DeformLossWeights, deformnet_losses
from sft.learned.model import ENCODERS, MODALITIES, DeformNet, DeformNetConfig
from sft.observation import normals_from_depth
from sft.settings import Settings

__all__ = ["TrainConfig", "train_deformnet", "depth_stats"]


def depth_stats(split, indices) -> tuple[float, float]:
    """Mean and standard deviation of the valid depth over the samples ``indices`` of a split."""
    scale = float(split.meta["depth_scale"])
    values = []
    for i in indices:
        d = np.asarray(split[i]["depth"]).astype(np.float32) / scale
        values.append(d[d > 0])
    v = np.concatenate(values) if values else np.ones(1)
    return float(v.mean()), float(max(v.std(), 1e-3))


class _PlacedDataset(torch.utils.data.Dataset):
    """Items of a ClothDataset plus the rigid placement each prediction starts from."""

    def __init__(self, base, indices, placed: dict):
        self.base, self.indices, self.placed = base, list(indices), placed

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, k: int) -> dict:
        i = self.indices[k]
        item = self.base[i]
        item["placed"], item["rot"] = self.placed[i]
        return item


def _placements(split, indices, template, relative_to: str, cache: Path, progress: bool) -> dict:
    """``{index: (placed (V, 3), rot (3, 3))}``, cached in ``cache`` (atomic) so a resume skips it."""
    from tqdm import tqdm

    from sft.learned.placement import placement
    from sft.observation import fill_depth_holes

    if relative_to == "rest":
        eye = torch.eye(3)
        return {i: (template.verts, eye) for i in indices}
    done: dict = {}
    if cache.exists():
        state = torch.load(cache, map_location="cpu", weights_only=True)
        done = {int(i): (p, r) for i, p, r in zip(state["index"].tolist(), state["placed"], state["rot"])}
    todo = [i for i in indices if i not in done]
    for i in tqdm(todo, desc="placements", disable=not progress or not todo):
        done[i] = placement(fill_depth_holes(split.observation(i)), template)  # as prediction places it
    if todo:
        import io

        from sft.io import atomic_write_bytes

        keys = sorted(done)
        buf = io.BytesIO()
        torch.save({"index": torch.tensor(keys), "placed": torch.stack([done[k][0] for k in keys]),
                    "rot": torch.stack([done[k][1] for k in keys])}, buf)
        atomic_write_bytes(cache, buf.getvalue())
    return done


def _dist():
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not torch.distributed.is_initialized():
        backend = "nccl" if torch.cuda.is_available() else "gloo"
        torch.distributed.init_process_group(backend)
    rank = torch.distributed.get_rank() if world > 1 else 0
    return world, rank


_RELATIVE_TO = ("placement", "rest")
_WEIGHT_DECAY = 1e-4


@dataclass(frozen=True)
class TrainConfig(Settings):
    """The settings of a DeformNet training run: everything that decides the trained weights.

    Where the data and the outputs are, where the run executes (device, memory layout) and whether
    it shows progress are arguments of :func:`train_deformnet`, not settings.

    Attributes:
        epochs: passes over the training pairs in all, >= 1 (a resumed run continues up to this).
        encoder: {'small', 'resnet18', 'resnet18-half'}, the image encoder (:mod:`sft.learned.model`).
        modalities: a non-empty subset of ('rgb', 'depth', 'normals'), the network's inputs.
        batch_size: pairs per optimizer step (per process under DDP), >= 1.
        lr: AdamW's initial learning rate, > 0; a cosine schedule takes it to 0 at ``epochs``.
        weights: the loss weights (:class:`~sft.learned.losses.DeformLossWeights`), each finite and >= 0.
        use_fourier: give the decoder UV Fourier features (False: the raw UVs).
        val_fraction: in [0, 1): without a separate validation split, the last ``val_fraction`` of
            each split's finished samples (at least one) is held out for validation.
        max_samples: use only the first N finished pairs of each split, N >= 1; None: all.
        seed: integer >= 0, seeds the weights' initialisation and the shuffling.
        relative_to: {'placement', 'rest'}, what the predicted displacements start from
            (:class:`~sft.learned.model.DeformNetConfig`).
        bf16: bfloat16 autocast for the forward pass (the loss and the optimizer step stay float32).
        depth_normals: in [0, 1], the share of training pairs (drawn anew per pair and step) whose
            normals input is computed from their depth (:func:`sft.observation.normals_from_depth`,
            what a camera's observation gives) instead of the renderer's exact face normals. Above
            0, each epoch's validation also measures the error with normals from depth
            (``val_vertex_error_depth_normals``), and the best epoch is the one with the lowest
            ``val_score``: the two errors weighted by this share.

    Raises:
        InputError: a value of the wrong type or outside its range, or an unknown choice.
    """

    epochs: int = 10
    encoder: str = "small"
    modalities: tuple[str, ...] = MODALITIES
    batch_size: int = 32
    lr: float = 1e-3
    weights: DeformLossWeights = PAPER_DEFORM_WEIGHTS
    use_fourier: bool = True
    val_fraction: float = 0.05
    max_samples: int | None = None
    seed: int = 0
    relative_to: str = "placement"
    bf16: bool = False
    depth_normals: float = 0.0

    def _check(self) -> None:
        for name, low in (("epochs", 1), ("batch_size", 1), ("seed", 0)):
            object.__setattr__(self, name, _integer(getattr(self, name), name, low))
        if self.max_samples is not None:
            object.__setattr__(self, "max_samples", _integer(self.max_samples, "max_samples", 1))
        lr = _real(self.lr, "lr")
        if not lr > 0:
            raise InputError(f"TrainConfig.lr must be a finite number > 0, got {self.lr!r}")
        object.__setattr__(self, "lr", lr)
        fraction = _real(self.val_fraction, "val_fraction")
        if not 0 <= fraction < 1:
            raise InputError(f"TrainConfig.val_fraction must be a number in [0, 1), got {self.val_fraction!r}")
        object.__setattr__(self, "val_fraction", fraction)
        share = _real(self.depth_normals, "depth_normals")
        if not 0 <= share <= 1:
            raise InputError(f"TrainConfig.depth_normals must be a number in [0, 1], got {self.depth_normals!r}")
        object.__setattr__(self, "depth_normals", share)
        for name in ("use_fourier", "bf16"):
            if not isinstance(getattr(self, name), bool):
                raise InputError(f"TrainConfig.{name} must be True or False, got {getattr(self, name)!r}")
        for name, choices in (("encoder", ENCODERS), ("relative_to", _RELATIVE_TO)):
            if getattr(self, name) not in choices:
                spelled = "{" + ", ".join(repr(c) for c in choices) + "}"
                raise InputError(f"TrainConfig.{name} must be one of {spelled}, got {getattr(self, name)!r}")
        modalities = self.modalities
        if isinstance(modalities, str) or not isinstance(modalities, (tuple, list)):
            raise InputError(f"TrainConfig.modalities must be a sequence of names from {MODALITIES}, got {modalities!r}")
        modalities = tuple(modalities)
        if not modalities or any(m not in MODALITIES for m in modalities):
            raise InputError(f"TrainConfig.modalities must be a non-empty subset of {MODALITIES}, got {modalities}")
        object.__setattr__(self, "modalities", modalities)
        if not isinstance(self.weights, DeformLossWeights):
            raise InputError(f"TrainConfig.weights must be a DeformLossWeights, got {type(self.weights).__name__}")
        for name, value in asdict(self.weights).items():
            if isinstance(value, bool) or not isinstance(value, numbers.Real) or not (math.isfinite(value) and value >= 0):
                raise InputError(f"TrainConfig.weights.{name} must be a finite number >= 0, got {value!r}")


def _integer(value, name: str, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < low:
        raise InputError(f"TrainConfig.{name} must be an integer >= {low}, got {value!r}")
    return int(value)


def _real(value, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
        raise InputError(f"TrainConfig.{name} must be a finite number, got {value!r}")
    return float(value)


def train_deformnet(
    data: str | os.PathLike | Sequence[str | os.PathLike],
    out: str | os.PathLike,
    config: TrainConfig | None = None,
    *,
    val_data: str | os.PathLike | None = None,
    init: str | os.PathLike | None = None,
    device: str = "cpu",
    channels_last: bool = False,
    progress: bool = True,
) -> dict:
    """Train (or resume training of) DeformNet; returns the history and the best validation error.

    Re-running with the same ``out`` resumes from ``out/last.pt`` (its weights, optimizer, schedule
    and history) up to ``config.epochs``.

    Args:
        data: a split folder made by ``sft generate`` (training pairs), or several (same template and
            image size; e.g. ``paper`` and ``folds`` pairs mixed); an entry may be a
            :class:`~sft.data.SplitData`, such as :meth:`~sft.data.SplitData.sensor_split` (the pairs
            as the simulated depth camera saw them: with the same split's exact pairs, a mix).
        out: output folder (checkpoints, history, loss curve).
        config: the training settings (:class:`TrainConfig`); None: the defaults. Stored as
            ``train_config`` (:meth:`TrainConfig.to_dict`) in ``best.pt`` and ``last.pt``.
        val_data: a separate validation split; else the last ``config.val_fraction`` of each split
            is held out.
        init: start from this checkpoint's weights and model config (fine-tuning; a fresh optimizer
            and schedule). Ignored when ``out`` already holds a run to resume.
        device: the torch device to train on.
        channels_last: keep the model's weights and the input images in ``torch.channels_last``.
        progress: progress bars and one line per epoch (rank 0 only).

    Returns:
        ``{"history": [one dict per epoch], "best_val_vertex_error": float, "out": str}``; the best
        error is the best epoch's ``val_score`` when ``config.depth_normals`` is above 0.

    Raises:
        InputError: no split, splits with other templates or image sizes, too few finished samples,
            or an ``out`` that holds a run with another template or encoder.
    """
    config = TrainConfig() if config is None else config
    if not isinstance(config, TrainConfig):
        raise TypeError(f"config must be a TrainConfig or None, got {type(config).__name__}")
    from tqdm import tqdm

    world, rank = _dist()
    torch.manual_seed(config.seed)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    datas = [data] if isinstance(data, (str, os.PathLike)) else list(data)
    if not datas:
        raise InputError("no training split given")
    splits, datas = _load_splits(datas)  # from here on a SplitData entry goes by its name
    template = splits[0].template
    train_parts, val_parts = _hold_out(datas, splits, config, separate_val=val_data is not None)
    val_split = None if val_data is None else _load_val_split(val_data, template, datas[0])
    dev = torch.device(device)
    last = out / "last.pt"
    model = _initial_model(_model_config(datas, splits, train_parts, config), template, dev,
                           init=None if last.exists() else init)
    start_epoch, history, best, generator_states = 0, [], math.inf, None
    if last.exists():
        model, opt, sched, start_epoch, history, generator_states = _resume(last, model.config, config, template, dev)
        best = min((h.get("val_score", h["val_vertex_error"]) for h in history), default=math.inf)
    else:
        opt, sched = _optimizer(model, config)
    if channels_last:  # after a resume too: the model is rebuilt there
        model = model.to(memory_format=torch.channels_last)
    net = torch.nn.parallel.DistributedDataParallel(model) if world > 1 else model

    train_set, val_set = _datasets(splits, train_parts, val_parts, val_split, template, model.config.relative_to, out,
                                   world=world, rank=rank, progress=progress and rank == 0)
    sampler = torch.utils.data.distributed.DistributedSampler(train_set, seed=config.seed) if world > 1 else None
    gen = torch.Generator().manual_seed(config.seed)
    faces, uvs, rest = template.faces.to(dev), template.uvs.to(dev), template.verts.to(dev)

    def forward(batch: dict) -> torch.Tensor:
        return _predict(net, batch, dev, channels_last=channels_last, bf16=config.bf16)

    draws = torch.Generator().manual_seed(config.seed + 1)
    if generator_states is not None:  # a resumed run goes on drawing where the stopped one was
        gen.set_state(generator_states["shuffle"])
        draws.set_state(generator_states["draws"])

    def train_forward(batch: dict) -> torch.Tensor:
        return forward(_with_depth_normals(batch, config.depth_normals, draws))

    def depth_forward(batch: dict) -> torch.Tensor:  # every pair: the training pairs' draws stay untouched
        return forward(_with_depth_normals(batch, 1.0, draws))

    def loader(dataset, shuffle: bool, epoch: int):
        return _loader(dataset, batch_size=config.batch_size, shuffle=shuffle, sampler=sampler, generator=gen,
                       world=world, epoch=epoch)

    for epoch in range(start_epoch, config.epochs):
        t0 = time.perf_counter()
        bar = tqdm(loader(train_set, True, epoch), desc=f"epoch {epoch + 1}/{config.epochs}",
                   disable=not progress or rank != 0, unit="batch")
        train_losses, _ = _train_epoch(net, bar, opt, train_forward, faces, uvs, rest, config.weights,
                                       report=lambda loss: bar.set_postfix(loss=f"{loss:.4g}"))
        sched.step()
        val_err = _evaluate(net, loader(val_set, False, epoch), forward)
        record = {"epoch": epoch + 1, **{f"train_{k}": v for k, v in train_losses.items()},
                  "val_vertex_error": val_err}
        score = val_err
        if config.depth_normals > 0:
            record["val_vertex_error_depth_normals"] = _evaluate(net, loader(val_set, False, epoch), depth_forward)
            score = (1.0 - config.depth_normals) * val_err + config.depth_normals * record["val_vertex_error_depth_normals"]
            record["val_score"] = score
        record.update(seconds=time.perf_counter() - t0, lr=opt.param_groups[0]["lr"])
        history.append(record)
        if rank == 0:
            improved = score < best
            best = min(best, score)
            _save_epoch(out, model, template, history, opt, sched, config, best=improved,
                        generators={"shuffle": gen.get_state(), "draws": draws.get_state()})
            if progress:
                print(f"epoch {epoch + 1}: train loss {record['train_total']:.4g}, val vertex error {val_err:.4f} ({record['seconds']:.0f} s)")
    return {"history": history, "best_val_vertex_error": best, "out": str(out)}


# --------------------------------------------------------------------------- data
def _load_splits(datas: list) -> tuple[list, list]:
    """``(splits, names)`` of ``datas`` (a split still being generated: only its finished samples are
    used; a :class:`SplitData` entry named by :attr:`SplitData.name`), refusing one whose template or
    image size differs from the first's."""
    from sft.data import load_split

    splits = [d if isinstance(d, SplitData) else load_split(d, allow_incomplete=True) for d in datas]
    datas = [s.name if isinstance(d, SplitData) else d for d, s in zip(datas, splits)]
    first = splits[0]
    for d, s in zip(datas[1:], splits[1:]):
        if template_signature(s.template) != template_signature(first.template):
            raise InputError(f"{d}: uses another template than {datas[0]}")
        if list(s.meta["image_size"]) != list(first.meta["image_size"]):
            raise InputError(f"{d}: image size {s.meta['image_size']} differs from {datas[0]}'s {first.meta['image_size']}")
    return splits, datas


def _hold_out(datas: list, splits: list, config: TrainConfig, *, separate_val: bool) -> tuple[list[list[int]], list[list[int]]]:
    """Per split, the sample indices to train on and to validate on: its finished samples (the
    first ``config.max_samples``), the last ``config.val_fraction`` of them (at least one) held out
    unless ``separate_val`` (a validation split is given; nothing is held out).

    Raises:
        InputError: a split with too few finished samples to train (and validate).
    """
    train_parts, val_parts = [], []
    for d, s in zip(datas, splits):
        done = np.nonzero(np.concatenate([np.asarray(p["done"]).reshape(-1) for p in s.parts]) != 0)[0].tolist()
        if config.max_samples is not None:
            done = done[: int(config.max_samples)]
        n = len(done)
        if n < (1 if separate_val else 2):
            raise InputError(f"{d}: only {n} finished samples; at least 2 are needed to train and validate")
        n_val = 0 if separate_val else max(1, int(round(config.val_fraction * n)))
        train_parts.append(done[: n - n_val])
        val_parts.append(done[n - n_val:])
        if not train_parts[-1]:
            raise InputError(f"{d}: not enough samples to train ({n})")
    return train_parts, val_parts


def _load_val_split(val_data, template, first_data):
    """The validation split, refusing one made with another template than ``template``."""
    from sft.data import load_split

    val_split = load_split(val_data)
    if template_signature(val_split.template) != template_signature(template):
        raise InputError(f"{val_data}: validation split uses another template than {first_data}")
    return val_split


def _datasets(splits, train_parts, val_parts, val_split, template, relative_to: str, out: Path, *, world: int,
              rank: int, progress: bool):
    """The training and validation datasets (each item with its rigid placement, cached in ``out``).

    One placement cache per split (the first keeps the single-split name ``placements.pt``, so older
    runs resume); ``placements-val.pt`` for a separate validation split. Under DDP rank 0 computes
    and caches the placements while the other ranks wait, then read its cache.
    """
    from sft.data.dataset import ClothDataset

    def shared_placements(split_data, indices, cache):
        if world == 1:
            return _placements(split_data, indices, template, relative_to, cache, progress)
        if rank == 0:
            _placements(split_data, indices, template, relative_to, cache, progress)
        torch.distributed.barrier()
        return _placements(split_data, indices, template, relative_to, cache, False)

    train_sets, val_sets = [], []
    for k, (s, tr, va) in enumerate(zip(splits, train_parts, val_parts)):
        cache = out / ("placements.pt" if k == 0 else f"placements-{k}.pt")
        placed = shared_placements(s, tr + va, cache)
        train_sets.append(_PlacedDataset(ClothDataset(s), tr, placed))
        if va:
            val_sets.append(_PlacedDataset(ClothDataset(s), va, placed))
    if val_split is not None:
        val_idx = list(range(len(val_split)))
        val_sets = [_PlacedDataset(ClothDataset(val_split), val_idx,
                                   shared_placements(val_split, val_idx, out / "placements-val.pt"))]
    train_set = train_sets[0] if len(train_sets) == 1 else torch.utils.data.ConcatDataset(train_sets)
    val_set = val_sets[0] if len(val_sets) == 1 else torch.utils.data.ConcatDataset(val_sets)
    return train_set, val_set


def _loader(dataset, *, batch_size: int, shuffle: bool, sampler, generator: torch.Generator, world: int,
            epoch: int) -> torch.utils.data.DataLoader:
    """Batches of ``dataset``: shuffled by ``generator`` (or by the DDP ``sampler``, set to ``epoch``)
    when ``shuffle``. A shuffled (training) loader drops a last partial batch, since batch norm
    cannot train on one sample, unless that batch is the only one."""
    if sampler is not None:
        sampler.set_epoch(epoch)
    drop = shuffle and len(dataset) > batch_size * world
    return torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=shuffle and sampler is None,
                                       sampler=sampler if shuffle else None, generator=generator, drop_last=drop)


# --------------------------------------------------------------------------- model
def _model_config(datas: list, splits: list, train_parts: list, config: TrainConfig) -> DeformNetConfig:
    """A fresh model's config: the template's size, the image size, the depth normalisation (mean
    and deviation of the valid depth over up to 200 training samples in all) and, in ``extra``, the
    loss weights, the data and the number of training pairs."""
    template = splits[0].template
    height, width = splits[0].meta["image_size"]
    stats = [depth_stats(s, part[: max(1, 200 // len(splits))]) for s, part in zip(splits, train_parts)]
    offset, scale = float(np.mean([m for m, _ in stats])), float(np.mean([sd for _, sd in stats]))
    data_names = str(datas[0]) if len(datas) == 1 else [str(d) for d in datas]
    return DeformNetConfig(num_verts=template.num_verts, image_size=(height, width), encoder=config.encoder,
                           modalities=tuple(config.modalities), use_fourier=config.use_fourier, depth_offset=offset,
                           depth_scale=scale, output_scale=float(template.shorter_side), relative_to=config.relative_to,
                           extra={"loss_weights": asdict(config.weights), "data": data_names,
                                  "train_samples": sum(len(p) for p in train_parts)})


def _initial_model(model_config: DeformNetConfig, template, device: torch.device, *, init=None) -> DeformNet:
    """A new DeformNet of ``model_config`` on ``device``, or, with ``init``, the checkpoint's model
    (its own config, ``extra`` updated with ``init`` and ``model_config``'s data and sample count).

    Raises:
        InputError: ``init`` is unreadable or made for another template.
    """
    if init is None:
        return DeformNet(model_config, template.uvs).to(device)
    from sft.learned.checkpoint import load_model

    model = load_model(init, template)  # refuses another template
    extra = {k: model_config.extra[k] for k in ("data", "train_samples")}
    model.config.extra = {**model.config.extra, "init": str(init), **extra}
    return model.to(device).train()


def _optimizer(model: torch.nn.Module, config: TrainConfig):
    """AdamW (weight decay 1e-4) with a cosine decay of the learning rate to 0 over ``config.epochs``."""
    epochs = config.epochs
    opt = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=_WEIGHT_DECAY)
    return opt, torch.optim.lr_scheduler.LambdaLR(opt, lambda e: 0.5 * (1 + math.cos(math.pi * min(e, epochs) / max(epochs, 1))))


def _resume(last: Path, model_config: DeformNetConfig, config: TrainConfig, template, device: torch.device):
    """The model, optimizer, schedule, epochs done, history and random generators' states (the
    shuffling's and the normals-from-depth draws'; None from a checkpoint written before they were
    saved) of the run in ``last``.

    Raises:
        InputError: ``last`` holds a run of another vertex count or encoder.
    """
    state = load_checkpoint(last)
    if state["config"]["num_verts"] != model_config.num_verts or state["config"]["encoder"] != config.encoder:
        raise InputError(f"{last}: a run with other settings is in {last.parent}; use another --out")
    model = DeformNet(DeformNetConfig(**state["config"]), template.uvs).to(device)
    model.load_state_dict(state["state_dict"])
    opt, sched = _optimizer(model, config)
    opt.load_state_dict(state["optimizer"])
    sched.load_state_dict(state["scheduler"])
    return model, opt, sched, int(state["epoch"]), list(state["history"]), state.get("generators")


def _predict(net: torch.nn.Module, batch: dict, device: torch.device, *, channels_last: bool = False,
             bf16: bool = False) -> torch.Tensor:
    """(B, V, 3) predicted vertices of a batch: ``placed + rot @ displacement`` per vertex, the
    network's displacement (in the placement's frame) turned and added to the rigid placement."""
    rgb, depth, normals = (batch[k].to(device) for k in ("rgb", "depth", "normals"))
    if channels_last:
        rgb, depth, normals = (x.contiguous(memory_format=torch.channels_last) for x in (rgb, depth, normals))
    with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
        disp = net(rgb, depth, normals)
    return batch["placed"].to(device) + torch.einsum("bij,bvj->bvi", batch["rot"].to(device), disp.float())


def _with_depth_normals(batch: dict, share: float, generator: torch.Generator) -> dict:
    """``batch`` with the normals of each pair replaced, with probability ``share`` (drawn from
    ``generator``; a share of 1 replaces all without drawing), by normals computed from its depth
    and intrinsics (:func:`sft.observation.normals_from_depth`); ``batch`` itself when none is drawn.

    Args:
        batch: ``depth`` (B, 1, H, W), ``normals`` (B, 3, H, W), ``intrinsics`` (B, 3, 3), ...
    """
    if share <= 0:
        return batch
    n = len(batch["depth"])
    pick = torch.ones(n, dtype=torch.bool) if share >= 1 else torch.rand(n, generator=generator) < share
    if not bool(pick.any()):
        return batch
    h, w = batch["depth"].shape[-2:]
    camera = Camera(batch["intrinsics"][pick].float(), None, width=w, height=h)
    normals = batch["normals"].clone()
    normals[pick] = normals_from_depth(batch["depth"][pick].float(), camera).to(normals.dtype)
    return {**batch, "normals": normals}


# --------------------------------------------------------------------------- epochs
def _train_epoch(net: torch.nn.Module, batches, opt: torch.optim.Optimizer, forward, faces: torch.Tensor,
                 uvs: torch.Tensor, rest: torch.Tensor, weights: DeformLossWeights, *, report=None) -> tuple[dict[str, float], int]:
    """One pass of optimizer steps over ``batches``; returns each loss term's mean over the samples
    (``total`` included) and the number of samples.

    Args:
        forward: batch -> (B, V, 3) predicted vertices. faces: (F, 3). uvs: (V, 2). rest: (V, 3).
        report: called after each step with the running mean of the total loss.
    """
    net.train()
    device = rest.device
    sums: dict[str, float] = {}
    count = 0
    for b in batches:
        losses = deformnet_losses(forward(b), b["verts"].to(device), faces, uvs, rest, weights)
        opt.zero_grad(set_to_none=True)
        losses["total"].backward()
        opt.step()
        k = len(b["verts"])
        count += k
        for name, v in losses.items():
            sums[name] = sums.get(name, 0.0) + float(v.detach()) * k
        if report is not None:
            report(sums["total"] / count)
    return {name: v / max(count, 1) for name, v in sums.items()}, count


def _evaluate(net: torch.nn.Module, batches, forward) -> float:
    """Mean vertex error (the mean over samples of each sample's mean vertex distance to the truth)
    of ``forward``'s predictions over ``batches``, in eval mode and without gradients."""
    net.eval()
    errs = []
    with torch.no_grad():
        for b in batches:
            pred = forward(b)
            errs.append((pred - b["verts"].to(pred.device)).norm(dim=-1).mean(-1).cpu())
    return float(torch.cat(errs).mean())


def _save_epoch(out: Path, model: DeformNet, template, history: list[dict], opt, sched, config: TrainConfig, *,
                best: bool, generators: dict[str, torch.Tensor] | None = None) -> None:
    """Write ``last.pt`` (what a resume needs: with ``generators``, the random generators' states),
    ``best.pt`` when ``best``, ``history.json`` and ``loss_curve.png`` after an epoch; both
    checkpoints carry ``train_config``."""
    epoch = history[-1]["epoch"]
    if best:
        save_checkpoint(out / "best.pt", model, template, epoch=epoch, history=history, train_config=config.to_dict())
    extra = {} if generators is None else {"generators": generators}
    save_checkpoint(out / "last.pt", model, template, epoch=epoch, history=history, optimizer=opt.state_dict(),
                    scheduler=sched.state_dict(), train_config=config.to_dict(), **extra)
    atomic_write_json(out / "history.json", history)
    _loss_curve(history, out / "loss_curve.png")


def _loss_curve(history: list[dict], path: Path) -> None:
    from sft.plotting import new_figure, save_png

    fig, ax = new_figure(1, 2, figsize=(9, 3.2))
    e = [h["epoch"] for h in history]
    ax[0].semilogy(e, [h["train_total"] for h in history], "o-")
    ax[0].set(xlabel="epoch", ylabel="train loss", title="training loss")
    ax[1].plot(e, [h["val_vertex_error"] for h in history], "o-", color="C1", label="given normals")
    if any("val_vertex_error_depth_normals" in h for h in history):
        ax[1].plot(e, [h.get("val_vertex_error_depth_normals", math.nan) for h in history], "s-", color="C2",
                   label="normals from depth")
        ax[1].legend()
    ax[1].set(xlabel="epoch", ylabel="mean vertex error", title="validation")
    fig.tight_layout()
    save_png(fig, path, dpi=100)
