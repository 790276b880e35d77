"""Training the family DeformNet (:mod:`sft.learned.general`) on splits made with ``sft generate --family``.

Each sample's inputs (crop, global inputs, placement) are computed once and cached in
``out/inputs-<k>.pt`` (atomic, so an interrupted run resumes without redoing them); an epoch then
only runs the network. The loss is the minimum over the grid's relabellings
(:func:`sft.family.grid_relabellings`) of the mean squared vertex error in shorter sides; some
samples lose their colour (``rgb_dropout``), so one model serves depth-only cameras too.

Outputs as :func:`sft.training.train.train_deformnet`'s: ``last.pt`` (resume), ``best.pt`` (lowest
validation error), ``history.json`` and ``loss_curve.png``.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import torch

from sft.errors import InputError
from sft.family import ClothFamily, grid_relabellings, grid_rest
from sft.learned.general import (FamilyDeformNet, FamilyNetConfig, check_grid_template, crop_inputs, family_state,
                                 global_inputs, load_family_model, vertex_queries)
from sft.settings import Settings, check_int, check_positive, check_range
from sft.training.loop import (cached_inputs, finished_samples, open_splits, optimizer_and_schedule, resume_state,
                               save_run, shuffling_generator, train_epoch, training_sets, run_config)

__all__ = ["FamilyTrainConfig", "train_family", "symmetric_displacement_loss"]

_MAX_SYMMETRIES = 8


@dataclass(frozen=True)
class FamilyTrainConfig(Settings):
    """The settings of a family DeformNet run.

    Attributes:
        epochs: passes over the training samples (a resumed run continues up to this).
        batch_size: samples per optimizer step.
        lr: AdamW's initial learning rate; cosine decay to 0 at ``epochs``.
        rgb_dropout: probability that a training sample's colour is withheld.
        val_fraction: the last fraction of each split's finished samples held out for validation.
        max_samples: use only the first N finished samples of each split (None: all).
        seed: initialisation and shuffling.
    """

    epochs: int = 10
    batch_size: int = 16
    lr: float = 1e-3
    rgb_dropout: float = 0.3
    val_fraction: float = 0.05
    max_samples: int | None = None
    seed: int = 0

    def _check(self) -> None:
        check_int("epochs", self.epochs, minimum=1)
        check_int("batch_size", self.batch_size, minimum=2)
        check_positive("lr", self.lr)
        check_range("rgb_dropout", self.rgb_dropout, 0.0, 1.0)
        check_range("val_fraction", self.val_fraction, 0.0, 1.0, hi_open=True)
        if self.max_samples is not None:
            check_int("max_samples", self.max_samples, minimum=2)
        check_int("seed", self.seed, minimum=0)


def symmetric_displacement_loss(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor
                                ) -> tuple[torch.Tensor, torch.Tensor]:
    """The minimum over relabellings of the mean squared error.

    Args:
        pred: (B, V, 3) predicted displacements.
        target: (B, S, V, 3) the true displacements under each of S relabellings.
        valid: (B, V) bool, the vertices that exist (padding False).

    Returns:
        ((B,) the per-sample minimum of the mean squared error over S, (B,) the index chosen).
    """
    w = valid.to(pred.dtype)[:, None, :]  # (B, 1, V)
    sq = ((pred[:, None] - target) ** 2).sum(-1)  # (B, S, V)
    mse = (sq * w).sum(-1) / w.sum(-1).clamp(min=1)
    best, index = mse.min(dim=1)
    return best, index


class _Samples(torch.utils.data.Dataset):
    """Cached inputs of one split's samples (each at its own vertex count; :func:`_collate` pads)."""

    def __init__(self, cache: dict, indices: list[int], frequencies: int):
        self.cache, self.indices, self.frequencies = cache, indices, frequencies

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, k: int) -> dict:
        c = self.cache[self.indices[k]]
        s = float(c["shorter_side"])
        rest, perms = c["rest"], c["perms"]  # (V, 3), (S, V)
        perms = torch.cat([perms, perms[:1].expand(_MAX_SYMMETRIES - len(perms), -1)], 0)
        # the true displacement under each relabelling, in the placement's frame: R^T (truth[p] - placed) / s
        target = ((c["verts"][perms] - c["placed"][None]) @ c["rot"]) / s  # (S, V, 3)
        return {"images": c["images"].float(), "globals": c["globals"].clone(),
                "queries": vertex_queries(rest, s, self.frequencies), "target": target}


def _cache_inputs(split, indices: list[int], config: FamilyNetConfig, path: Path, progress: bool) -> dict:
    """``{index: inputs}`` for every sample of ``indices`` (computed once, kept in ``path``)."""
    from sft.learned.placement import placement
    from sft.observation import fill_depth_holes

    def make(i: int) -> dict:
        if split.is_family:  # a new texture per sample: only the grid's relabellings are known
            spec = split.cloth(i)
            template = spec.template()
            rest = torch.from_numpy(grid_rest(spec))
            perms = torch.from_numpy(grid_relabellings(spec.ny, spec.nx))
        else:  # one cloth (fine-tuning): the relabellings its texture does not break
            template = split.template
            check_grid_template(template)
            rest, perms = template.verts.float(), template.symmetries()
        obs = fill_depth_holes(split.observation(i))  # as prediction gives it to the network
        placed, rot = placement(obs, template)
        images, side = crop_inputs(obs, template.shorter_side, size=config.image_size, margin=config.crop_margin)
        return {
            "images": images.half(), "globals": global_inputs(obs, rot, template, side, True),
            "placed": placed.float(), "rot": rot.float(), "verts": split.verts(i).float(),
            "rest": rest, "perms": perms, "num_verts": template.num_verts, "shorter_side": template.shorter_side,
        }

    return cached_inputs(path, indices, make, progress=progress)


def _collate(batch: list[dict], rng: torch.Generator, p: float) -> dict:
    """Stack a batch, padding the vertices to the batch's largest cloth (``valid`` marks the real
    ones), and withhold the colour of each sample that has it with probability ``p``."""
    v = max(b["queries"].shape[0] for b in batch)
    out = {
        "images": torch.stack([b["images"] for b in batch]),
        "globals": torch.stack([b["globals"] for b in batch]),
        "queries": torch.stack([torch.nn.functional.pad(b["queries"], (0, 0, 0, v - len(b["queries"]))) for b in batch]),
        "target": torch.stack([torch.nn.functional.pad(b["target"], (0, 0, 0, v - b["target"].shape[1])) for b in batch]),
        "valid": torch.stack([torch.arange(v) < len(b["queries"]) for b in batch]),
    }
    if p > 0:
        drop = (torch.rand(len(batch), generator=rng) < p) & (out["globals"][:, 11] > 0.5)
        out["images"][drop, :3] = 0.0
        out["globals"][drop, 11] = 0.0
    return out


def train_family(data: str | os.PathLike | Sequence[str | os.PathLike], out: str | os.PathLike,
                 config: FamilyTrainConfig | None = None, *, net: FamilyNetConfig | None = None,
                 val_data: str | os.PathLike | None = None, init: str | os.PathLike | None = None,
                 progress: bool = True) -> dict:
    """Train (or resume) the family DeformNet on family splits; returns the history and best error.

    Args:
        data: split folders made with ``sft generate --family`` (samples still being made are left
            out), or, to fine-tune for one cloth, splits of one grid template (``sft generate
            --template T.obj``; its loss takes the relabellings its texture does not break).
        out: output folder; re-running with the same one resumes.
        config: :class:`FamilyTrainConfig`.
        net: the model's :class:`~sft.learned.general.FamilyNetConfig` for a new run.
        val_data: a family split to validate on (its finished samples); then nothing of ``data``
            is held out, and a split still being made can grow between resumed runs without its
            samples moving between training and validation.
        init: a family checkpoint to start from (its model config and weights; a fresh optimizer).
            Ignored when ``out`` holds a run to resume.

    Raises:
        InputError: a split that is not a family split, or too few finished samples.
    """

    from sft.data import load_split

    config = FamilyTrainConfig() if config is None else config
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    datas, splits = open_splits(data)
    for d, s in zip(datas, splits):
        if not s.is_family:
            check_grid_template(s.template)
    families = [ClothFamily.from_dict(s.meta["family"]) for s in splits if s.is_family]
    torch.manual_seed(config.seed)
    state = resume_state(out)
    net, start = run_config(state, init, net, FamilyNetConfig, load_family_model)
    if start is not None:
        net.extra = {**net.extra, "init": str(init)}
    if not net.family:
        if not families:
            raise InputError("a new family model needs a family split (`sft generate --family`), or --init a family checkpoint")
        net.family = families[0].to_dict()
    net.extra = {**net.extra, "data": [str(d) for d in datas]}
    model = FamilyDeformNet(net)
    opt, sched, history = optimizer_and_schedule(model, config.lr, config.epochs, state=state,
                                                 init=start)

    train_sets, val_sets = training_sets(
        datas, splits, max_samples=config.max_samples, val_fraction=config.val_fraction, hold_out=val_data is None,
        cache=lambda s, idx, k: _cache_inputs(s, idx, net, out / f"inputs-{k}.pt", progress),
        dataset=lambda inputs, idx: _Samples(inputs, idx, net.fourier_frequencies))
    if val_data is not None:
        v = load_split(val_data, allow_incomplete=True)
        if not v.is_family:
            check_grid_template(v.template)
        finished = finished_samples(v, val_data, minimum=1)
        val_sets.append(_Samples(_cache_inputs(v, finished, net, out / "inputs-val.pt", progress), finished,
                                 net.fourier_frequencies))
    train_set = torch.utils.data.ConcatDataset(train_sets)
    val_set = torch.utils.data.ConcatDataset(val_sets)
    gen = shuffling_generator(config.seed, state)
    best = min((h["val_error"] for h in history), default=math.inf)

    def loss_fn(b: dict):
        loss, _ = symmetric_displacement_loss(model(b["images"], b["globals"], b["queries"]), b["target"], b["valid"])
        return loss, loss.mean()

    for epoch in range(len(history), config.epochs):
        t0 = time.perf_counter()
        train_loss = train_epoch(model, opt, train_set, batch_size=config.batch_size, generator=gen,
                                 collate=lambda b: _collate(b, gen, config.rgb_dropout), loss_fn=loss_fn,
                                 desc=f"epoch {epoch + 1}/{config.epochs}", progress=progress)
        sched.step()
        val = _validate(model, val_set)
        record = {"epoch": epoch + 1, "train_loss": train_loss, **val, "seconds": time.perf_counter() - t0,
                  "lr": opt.param_groups[0]["lr"]}
        history.append(record)
        improved = val["val_error"] < best
        best = min(best, val["val_error"])
        _save(out, model, opt, sched, history, config, improved, gen)
        if progress:
            print(f"epoch {epoch + 1}: train {record['train_loss']:.4g}, val error {val['val_error']:.4f} "
                  f"(without colour {val['val_error_no_rgb']:.4f}; flat placement {val['val_placement_error']:.4f}) "
                  f"shorter sides, {record['seconds']:.0f} s")
    return {"history": history, "best_val_error": best, "out": str(out)}


def _validate(model: FamilyDeformNet, val_set) -> dict:
    """Mean symmetric vertex error in shorter sides, with and without colour, and that of the flat
    placement the prediction starts from."""
    model.eval()
    out = {}
    with torch.no_grad():
        for key, drop in (("val_error", 0.0), ("val_error_no_rgb", 1.0), ("val_placement_error", None)):
            errs = []
            loader = torch.utils.data.DataLoader(val_set, batch_size=32, shuffle=False,
                                                 collate_fn=lambda b, d=drop: _collate(b, torch.Generator(), d or 0.0))
            for b in loader:
                pred = model(b["images"], b["globals"], b["queries"]) if drop is not None else torch.zeros_like(b["target"][:, 0])
                _, idx = symmetric_displacement_loss(pred, b["target"], b["valid"])
                tgt = b["target"][torch.arange(len(idx)), idx]
                w = b["valid"].float()
                errs.append(((pred - tgt).norm(dim=-1) * w).sum(-1) / w.sum(-1))
            out[key] = float(torch.cat(errs).mean())
    return out


def _save(out: Path, model, opt, sched, history, config: FamilyTrainConfig, best: bool,
          generator: torch.Generator | None = None) -> None:
    """Write ``last.pt`` (what a resume needs: the optimiser, schedule and, with ``generator``, the
    shuffling's random state), ``best.pt`` when ``best``, ``history.json`` and ``loss_curve.png``."""
    save_run(out, family_state(model, history=history, train_config=config.to_dict()), opt, sched, history, best, generator)
    from sft.plotting import new_figure, save_png

    fig, ax = new_figure(1, 1, figsize=(5, 3.2))
    e = [h["epoch"] for h in history]
    ax.plot(e, [h["val_error"] for h in history], "o-", label="validation")
    ax.plot(e, [h["val_error_no_rgb"] for h in history], "s--", label="validation, no colour")
    ax.plot(e, [h["val_placement_error"] for h in history], ":", color="grey", label="flat placement")
    ax.set(xlabel="epoch", ylabel="symmetric vertex error (shorter sides)")
    ax.legend()
    fig.tight_layout()
    save_png(fig, out / "loss_curve.png", dpi=100)
