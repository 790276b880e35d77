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

import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import torch

from sft.errors import InputError
from sft.learned.dense import (DenseCorrespondenceNet, DenseNetConfig, dense_inputs, dense_state, dense_targets,
                               load_dense_model, mirror_average, mirror_inputs, output_mask, plane_symmetries, symmetric_dense_loss, template_key,
                               texture_symmetries)
from sft.settings import check_range
from sft.training.family import FamilyTrainConfig
from sft.training.loop import (cached_inputs, finished_samples, open_splits, optimizer_and_schedule, resume_state,
                               save_run, shuffling_generator, train_epoch, training_sets, run_config)

__all__ = ["DenseTrainConfig", "dense_errors", "train_dense"]

_MAX_MAPS = 8


@dataclass(frozen=True)
class DenseTrainConfig(FamilyTrainConfig):
    """The settings of a dense-correspondence run: the family trainer's
    (:class:`~sft.training.family.FamilyTrainConfig`: epochs, batch size, learning rate, colour
    dropout, the held-out share, the sample cap, the seed), ``error_weight``, the weight of the
    error head's loss, and ``flip``, the probability that a training sample is mirrored left to
    right (its cloth's mirror image is a cloth too, seen from its back)."""

    error_weight: float = 0.1
    flip: float = 0.0

    def _check(self) -> None:
        super()._check()
        check_range("error_weight", self.error_weight, 0.0, 100.0)
        check_range("flip", self.flip, 0.0, 1.0)


def _sample_inputs(split, i: int, config: DenseNetConfig) -> dict:
    """One sample's cached inputs: the crop (half precision), the target, its pixels and the maps."""
    from sft.observation import fill_depth_holes

    # a family sample's texture plays no part here (the crop, the targets and the rectangle's
    # symmetries need its geometry only): a plain template of its grid, cheaper to make
    template = replace(split.cloth(i), texture="plain", texture_seed=0).template() if split.is_family else split.template
    obs = fill_depth_holes(split.observation(i))
    images, box = dense_inputs(obs, template, config)
    target, hit = dense_targets(split.verts(i), template, obs.camera, box, config.output_size)
    # a new texture per sample says nothing of the labelling; one cloth's texture keeps only its symmetries
    maps = plane_symmetries(template) if split.is_family else texture_symmetries(template)
    maps = torch.cat([maps, maps[:1].expand(_MAX_MAPS - len(maps), -1, -1)], 0)
    return {"images": images.half(), "target": target.half(), "hit": hit, "maps": maps}


def _cache(split, indices: list[int], config: DenseNetConfig, path: Path, progress: bool) -> dict:
    """``{index: inputs}`` for every sample of ``indices`` (computed once, kept in ``path``)."""
    return cached_inputs(path, indices, lambda i: _sample_inputs(split, i, config), progress=progress)


class _Samples(torch.utils.data.Dataset):
    def __init__(self, cache: dict, indices: list[int]):
        self.cache, self.indices = cache, indices

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, k: int) -> dict:
        return self.cache[self.indices[k]]


def _collate(batch: list[dict], rng: torch.Generator, p: float, flip: float = 0.0) -> dict:
    out = {
        "images": torch.stack([b["images"] for b in batch]).float(),
        "target": torch.stack([b["target"] for b in batch]).float(),
        "hit": torch.stack([b["hit"] for b in batch]),
        "maps": torch.stack([b["maps"] for b in batch]),
    }
    if p > 0:
        drop = torch.rand(len(batch), generator=rng) < p
        out["images"][drop, :3] = 0.0
    if flip > 0:
        out = _mirror(out, torch.rand(len(batch), generator=rng) < flip)
    # a pixel counts where the cloth is seen in the crop and the exact render hits it
    out["valid"] = out["hit"] & output_mask(out["images"])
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
        val_data: splits to validate on (their finished samples); without any, the last
            ``val_fraction`` of each training split is held out.
        init: a dense checkpoint to start from (ignored when ``out`` holds a run to resume).

    Splits of one cloth (not family splits) fine-tune for that cloth: the loss then takes only the
    symmetries its texture keeps, and the checkpoint records the cloth (:func:`~sft.learned.dense.template_key`).

    Raises:
        InputError: no split, too few finished samples, or one-cloth splits of different cloths.
    """
    config = DenseTrainConfig() if config is None else config
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    datas, splits = open_splits(data)
    vals = [val_data] if isinstance(val_data, (str, os.PathLike)) else list(val_data)
    torch.manual_seed(config.seed)
    state = resume_state(out)
    net, start = run_config(state, init, net, DenseNetConfig, load_dense_model)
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
    opt, sched, history = optimizer_and_schedule(model, config.lr, config.epochs, state=state,
                                                 init=start)

    train_sets, val_sets = training_sets(
        datas, splits, max_samples=config.max_samples, val_fraction=config.val_fraction, hold_out=not vals,
        cache=lambda s, idx, k: _cache(s, idx, net, out / f"inputs-{k}.pt", progress), dataset=_Samples)
    val_sets += [_split_samples(d, net, out / f"inputs-val-{k}.pt", None, progress) for k, d in enumerate(vals)]
    train_set = torch.utils.data.ConcatDataset(train_sets)
    gen = shuffling_generator(config.seed, state)
    best = min((h["val_error"] for h in history), default=math.inf)

    def loss_fn(b: dict):
        loss, head, _ = symmetric_dense_loss(model(b["images"]), b["target"], b["valid"], b["maps"])
        return loss, (loss + config.error_weight * head).mean()

    for epoch in range(len(history), config.epochs):
        t0 = time.perf_counter()
        train_error = train_epoch(model, opt, train_set, batch_size=config.batch_size, generator=gen,
                                  collate=lambda b: _collate(b, gen, config.rgb_dropout, config.flip), loss_fn=loss_fn,
                                  desc=f"epoch {epoch + 1}/{config.epochs}", progress=progress)
        sched.step()
        val = {f"val_error{'' if k == 0 else f'_{k}'}": e for k, e in enumerate(_validate(model, s) for s in val_sets)}
        record = {"epoch": epoch + 1, "train_error": train_error, **val,
                  "seconds": time.perf_counter() - t0, "lr": opt.param_groups[0]["lr"]}
        history.append(record)
        improved = val["val_error"] < best
        best = min(best, val["val_error"])
        _save(out, model, opt, sched, history, config, improved, gen)
        if progress:
            print(f"epoch {epoch + 1}: train {record['train_error']:.4f}, "
                  + ", ".join(f"{k} {v:.4f}" for k, v in val.items()) + f" shorter sides, {record['seconds']:.0f} s")
    return {"history": history, "best_val_error": best, "out": str(out)}


def _mirror(batch: dict, which: torch.Tensor) -> dict:
    """The batch with the samples ``which`` (B,) bool mirrored left to right: the image of the
    cloth's mirror image (its back seen where its front was), with the same rest position at each
    mirrored pixel (:func:`~sft.learned.dense.mirror_inputs`)."""
    images, target, hit = batch["images"].clone(), batch["target"].clone(), batch["hit"].clone()
    images[which] = mirror_inputs(images[which])
    target[which] = target[which].flip(-1)
    hit[which] = hit[which].flip(-1)
    return {**batch, "images": images, "target": target, "hit": hit}


def dense_errors(model: DenseCorrespondenceNet, data: str | os.PathLike, limit: int | None = None, *,
                 cache: str | os.PathLike | None = None, mirror: bool = False, progress: bool = False) -> torch.Tensor:
    """(N,) the model's error on each of a split's first ``limit`` finished samples: the mean over
    the cloth's pixels of the position error (shorter sides) under the best symmetry (a family
    split's rectangle symmetries, one cloth's split's texture symmetries), as the training's
    validation measures it.

    Args:
        model: a :class:`~sft.learned.dense.DenseCorrespondenceNet` (:func:`~sft.learned.dense.load_dense_model`).
        data: a split folder (``sft generate``).
        limit: at most this many samples (None: every finished one).
        cache: a file that keeps the inputs between calls (None: computed each time).
        mirror: score the prediction averaged with the mirror image's
            (:func:`~sft.learned.dense.mirror_average`).

    Raises:
        InputError: the split has no finished sample.
    """
    return _errors(model, _split_samples(data, model.config, cache, limit, progress), mirror)


def _split_samples(data, config: DenseNetConfig, cache, limit: int | None, progress: bool) -> _Samples:
    """A split's first ``limit`` finished samples (at least one; None: all) with their inputs, kept
    in the file ``cache`` when one is given."""
    from sft.data import load_split

    split = load_split(data, allow_incomplete=True)
    finished = finished_samples(split, data, limit, minimum=1)
    inputs = (_cache(split, finished, config, Path(cache), progress) if cache is not None
              else {i: _sample_inputs(split, i, config) for i in finished})
    return _Samples(inputs, finished)


def _errors(model: DenseCorrespondenceNet, samples, mirror: bool = False) -> torch.Tensor:
    """(N,) the mean symmetric position error (shorter sides) over each sample's pixels."""
    model.eval()
    errs = []
    with torch.no_grad():
        loader = torch.utils.data.DataLoader(samples, batch_size=32, shuffle=False,
                                             collate_fn=lambda b: _collate(b, torch.Generator(), 0.0))
        for b in loader:
            out = mirror_average(model, b["images"], b["maps"]) if mirror else model(b["images"])
            loss, _, _ = symmetric_dense_loss(out, b["target"], b["valid"], b["maps"])
            errs.append(loss)
    return torch.cat(errs)


def _validate(model: DenseCorrespondenceNet, val_set) -> float:
    """The mean over samples of the mean symmetric position error (shorter sides) over their pixels."""
    return float(_errors(model, val_set).mean())


def _save(out: Path, model, opt, sched, history, config: DenseTrainConfig, best: bool, generator: torch.Generator) -> None:
    save_run(out, dense_state(model, history=history, train_config=config.to_dict()), opt, sched, history, best, generator)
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
