"""Training the dense-correspondence network (:mod:`sft.learned.dense`) on splits made with
``sft generate`` (family splits, or one grid cloth's).

Each sample's input crop and its exact target (the rest position seen at each output pixel,
:func:`sft.learned.dense.dense_targets`) are computed once and cached in ``out/inputs-<k>.pt``
(atomic, so an interrupted run resumes without redoing them). The loss is the minimum over the
rectangle's symmetries of the mean position error (:func:`sft.learned.dense.symmetric_dense_loss`)
plus the error head's; some samples lose their colour (``rgb_dropout``), so one model serves
depth-only cameras too.

Outputs: ``last.pt`` (resume), ``best.pt`` (lowest validation error), ``history.json`` and
``loss_curve.png``.
"""

from __future__ import annotations

import io
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from sft.errors import InputError
from sft.io import atomic_write_bytes, atomic_write_json
from sft.learned.dense import (DenseCorrespondenceNet, DenseNetConfig, dense_inputs, dense_state, dense_targets,
                               load_dense_model, plane_symmetries, symmetric_dense_loss, template_key,
                               texture_symmetries)
from sft.settings import Settings, check_int, check_positive, check_range

__all__ = ["DenseTrainConfig", "train_dense"]

_MAX_MAPS = 8


@dataclass(frozen=True)
class DenseTrainConfig(Settings):
    """The settings of a dense-correspondence run.

    Attributes:
        epochs: passes over the training samples (a resumed run continues up to this).
        batch_size: samples per optimizer step.
        lr: AdamW's initial learning rate; cosine decay to 0 at ``epochs``.
        rgb_dropout: probability that a training sample's colour is withheld.
        error_weight: weight of the error head's loss.
        max_samples: use only the first N finished samples of each split (None: all).
        seed: initialisation and shuffling.
    """

    epochs: int = 10
    batch_size: int = 16
    lr: float = 1e-3
    rgb_dropout: float = 0.3
    error_weight: float = 0.1
    max_samples: int | None = None
    seed: int = 0

    def _check(self) -> None:
        check_int("epochs", self.epochs, minimum=1)
        check_int("batch_size", self.batch_size, minimum=2)
        check_positive("lr", self.lr)
        check_range("rgb_dropout", self.rgb_dropout, 0.0, 1.0)
        check_range("error_weight", self.error_weight, 0.0, 100.0)
        if self.max_samples is not None:
            check_int("max_samples", self.max_samples, minimum=2)
        check_int("seed", self.seed, minimum=0)


def _sample_inputs(split, i: int, config: DenseNetConfig) -> dict:
    """One sample's cached inputs: the crop (half precision), the target, its pixels and the maps."""
    from sft.observation import fill_depth_holes

    template = split.template_at(i)
    obs = fill_depth_holes(split.observation(i))
    images, box = dense_inputs(obs, template, config)
    target, hit = dense_targets(split.verts(i), template, obs.camera, box, config.output_size)
    # a new texture per sample says nothing of the labelling; one cloth's texture keeps only its symmetries
    maps = plane_symmetries(template) if split.is_family else texture_symmetries(template)
    maps = torch.cat([maps, maps[:1].expand(_MAX_MAPS - len(maps), -1, -1)], 0)
    return {"images": images.half(), "target": target.half(), "hit": hit, "maps": maps}


def _cache(split, indices: list[int], config: DenseNetConfig, path: Path, progress: bool) -> dict:
    """``{index: inputs}`` for every sample of ``indices`` (computed once, kept in ``path``)."""
    from tqdm import tqdm

    done: dict = {}
    if path.exists():
        done = {int(k): v for k, v in torch.load(path, map_location="cpu", weights_only=True).items()}
    todo = [i for i in indices if i not in done]
    for n, i in enumerate(tqdm(todo, desc="inputs", disable=not progress or not todo, unit="sample")):
        done[i] = _sample_inputs(split, i, config)
        if (n + 1) % 500 == 0 or n + 1 == len(todo):
            buf = io.BytesIO()
            torch.save(done, buf)
            atomic_write_bytes(path, buf.getvalue())
    return done


class _Samples(torch.utils.data.Dataset):
    def __init__(self, cache: dict, indices: list[int]):
        self.cache, self.indices = cache, indices

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, k: int) -> dict:
        return self.cache[self.indices[k]]


def _collate(batch: list[dict], rng: torch.Generator, p: float) -> dict:
    out = {
        "images": torch.stack([b["images"] for b in batch]).float(),
        "target": torch.stack([b["target"] for b in batch]).float(),
        "hit": torch.stack([b["hit"] for b in batch]),
        "maps": torch.stack([b["maps"] for b in batch]),
    }
    if p > 0:
        drop = torch.rand(len(batch), generator=rng) < p
        out["images"][drop, :3] = 0.0
    # a pixel counts where the cloth is seen in the crop and the exact render hits it
    out["valid"] = out["hit"] & (out["images"][:, 4, ::2, ::2] > 0.5)
    return out


def train_dense(data: str | os.PathLike | Sequence[str | os.PathLike], out: str | os.PathLike,
                config: DenseTrainConfig | None = None, *, net: DenseNetConfig | None = None,
                val_data: str | os.PathLike | Sequence[str | os.PathLike] = (), init: str | os.PathLike | None = None,
                progress: bool = True) -> dict:
    """Train (or resume) the dense-correspondence network; returns the history and best error.

    Args:
        data: split folders (``sft generate``; samples still being made are left out).
        out: output folder; re-running with the same one resumes.
        config: :class:`DenseTrainConfig`.
        net: the model's :class:`~sft.learned.dense.DenseNetConfig` for a new run.
        val_data: splits to validate on (their finished samples); without any, the last 5% of each
            training split is held out.
        init: a dense checkpoint to start from (ignored when ``out`` holds a run to resume).

    Splits of one cloth (not family splits) fine-tune for that cloth: the loss then takes only the
    symmetries its texture keeps, and the checkpoint records the cloth (:func:`~sft.learned.dense.template_key`).

    Raises:
        InputError: no split, too few finished samples, or one-cloth splits of different cloths.
    """
    from tqdm import tqdm

    from sft.data import load_split

    config = DenseTrainConfig() if config is None else config
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    datas = [data] if isinstance(data, (str, os.PathLike)) else list(data)
    vals = [val_data] if isinstance(val_data, (str, os.PathLike)) else list(val_data)
    if not datas:
        raise InputError("no training split given")
    from sft.data.dataset import SplitData

    splits = [d if isinstance(d, SplitData) else load_split(d, allow_incomplete=True) for d in datas]
    datas = [s.name if isinstance(d, SplitData) else d for d, s in zip(datas, splits)]
    torch.manual_seed(config.seed)
    last = out / "last.pt"
    state = torch.load(last, map_location="cpu", weights_only=True) if last.exists() else None
    if state is not None:
        net = DenseNetConfig(**state["config"])
    elif init is not None:
        start = load_dense_model(init)
        net = start.config
    elif net is None:
        net = DenseNetConfig()
    if not net.family:
        fams = [s.meta["family"] for s in splits if s.is_family]
        net.family = dict(fams[0]) if fams else {}
    if state is None and not any(s.is_family for s in splits):  # one cloth: the model learns its labelling
        keys = [template_key(s.template) for s in splits]
        if any(k != keys[0] for k in keys):
            raise InputError("the splits hold different cloths; train a dense model for one cloth, or on family splits")
        net.template = keys[0]
    net.extra = {**net.extra, "data": [str(d) for d in datas]}
    model = DenseCorrespondenceNet(net)
    opt = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda e: 0.5 * (1 + math.cos(math.pi * min(e, config.epochs) / config.epochs)))
    history: list[dict] = []
    if state is None and init is not None:
        model.load_state_dict(start.state_dict())
    if state is not None:
        model.load_state_dict(state["state_dict"])
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        history = list(state["history"])

    train_sets, val_sets = [], []
    for k, (d, s) in enumerate(zip(datas, splits)):
        finished = np.flatnonzero(s.field("done") != 0).tolist()
        if config.max_samples is not None:
            finished = finished[: config.max_samples]
        if len(finished) < 2:
            raise InputError(f"{d}: only {len(finished)} finished samples; at least 2 are needed")
        n_val = 0 if vals else max(1, int(round(0.05 * len(finished))))
        cache = _cache(s, finished, net, out / f"inputs-{k}.pt", progress)
        train_sets.append(_Samples(cache, finished[: len(finished) - n_val]))
        if n_val:
            val_sets.append(_Samples(cache, finished[-n_val:]))
    for k, d in enumerate(vals):
        v = load_split(d, allow_incomplete=True)
        finished = np.flatnonzero(v.field("done") != 0).tolist()
        if not finished:
            raise InputError(f"{d}: no finished samples to validate on")
        val_sets.append(_Samples(_cache(v, finished, net, out / f"inputs-val-{k}.pt", progress), finished))
    train_set = torch.utils.data.ConcatDataset(train_sets)
    gen = torch.Generator().manual_seed(config.seed)
    if state is not None and "generator" in state:
        gen.set_state(state["generator"])
    best = min((h["val_error"] for h in history), default=math.inf)

    for epoch in range(len(history), config.epochs):
        t0 = time.perf_counter()
        model.train()
        loader = torch.utils.data.DataLoader(train_set, batch_size=config.batch_size, shuffle=True, generator=gen,
                                             drop_last=len(train_set) > config.batch_size,
                                             collate_fn=lambda b: _collate(b, gen, config.rgb_dropout))
        total, count = 0.0, 0
        bar = tqdm(loader, desc=f"epoch {epoch + 1}/{config.epochs}", disable=not progress, unit="batch")
        for b in bar:
            loss, head, _ = symmetric_dense_loss(model(b["images"]), b["target"], b["valid"], b["maps"])
            opt.zero_grad(set_to_none=True)
            (loss + config.error_weight * head).mean().backward()
            opt.step()
            total += float(loss.detach().sum())
            count += len(loss)
            bar.set_postfix(loss=f"{total / count:.4g}")
        sched.step()
        val = {f"val_error{'' if k == 0 else f'_{k}'}": e for k, e in enumerate(_validate(model, s) for s in val_sets)}
        record = {"epoch": epoch + 1, "train_error": total / max(count, 1), **val,
                  "seconds": time.perf_counter() - t0, "lr": opt.param_groups[0]["lr"]}
        history.append(record)
        improved = val["val_error"] < best
        best = min(best, val["val_error"])
        _save(out, model, opt, sched, history, config, improved, gen)
        if progress:
            print(f"epoch {epoch + 1}: train {record['train_error']:.4f}, "
                  + ", ".join(f"{k} {v:.4f}" for k, v in val.items()) + f" shorter sides, {record['seconds']:.0f} s")
    return {"history": history, "best_val_error": best, "out": str(out)}


def _validate(model: DenseCorrespondenceNet, val_set) -> float:
    """The mean over samples of the mean symmetric position error (shorter sides) over their pixels."""
    model.eval()
    errs = []
    with torch.no_grad():
        loader = torch.utils.data.DataLoader(val_set, batch_size=32, shuffle=False,
                                             collate_fn=lambda b: _collate(b, torch.Generator(), 0.0))
        for b in loader:
            loss, _, _ = symmetric_dense_loss(model(b["images"]), b["target"], b["valid"], b["maps"])
            errs.append(loss)
    return float(torch.cat(errs).mean())


def _save(out: Path, model, opt, sched, history, config: DenseTrainConfig, best: bool, generator: torch.Generator) -> None:
    state = dense_state(model, history=history, train_config=config.to_dict())
    if best:
        buf = io.BytesIO()
        torch.save(state, buf)
        atomic_write_bytes(out / "best.pt", buf.getvalue())
    buf = io.BytesIO()
    torch.save({**state, "optimizer": opt.state_dict(), "scheduler": sched.state_dict(), "generator": generator.get_state()}, buf)
    atomic_write_bytes(out / "last.pt", buf.getvalue())
    atomic_write_json(out / "history.json", history)
    from sft.plotting import new_figure, save_png

    fig, ax = new_figure(1, 1, figsize=(5, 3.2))
    e = [h["epoch"] for h in history]
    ax.plot(e, [h["train_error"] for h in history], "o-", label="training")
    for key in [k for k in history[-1] if k.startswith("val_error")]:
        ax.plot(e, [h.get(key) for h in history], "s--", label=key.replace("_", " "))
    ax.set(xlabel="epoch", ylabel="position error (shorter sides)")
    ax.legend()
    fig.tight_layout()
    save_png(fig, out / "loss_curve.png", dpi=100)
