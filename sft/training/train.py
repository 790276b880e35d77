"""Training DeformNet on a generated split: validation each epoch, best checkpoint kept, resume
after a crash, optional bf16 autocast and channels_last, and multi-process data parallelism
(PyTorch DDP; launched by ``torchrun``, gloo on CPU, nccl on GPUs).

``out/`` receives ``last.pt`` (weights, optimizer, epoch, history: what a resume needs, written
atomically every epoch), ``best.pt`` (lowest validation vertex error), ``history.json`` and
``loss_curve.png``.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import asdict
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from sft.errors import InputError
from sft.io import atomic_write_json
from sft.learned.checkpoint import load_checkpoint, save_checkpoint, template_signature
from sft.learned.losses import PAPER_DEFORM_WEIGHTS, DeformLossWeights, deformnet_losses
from sft.learned.model import DeformNet, DeformNetConfig

__all__ = ["train_deformnet", "depth_stats"]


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

    if relative_to == "rest":
        eye = torch.eye(3)
        return {i: (template.verts, eye) for i in indices}
    done: dict = {}
    if cache.exists():
        state = torch.load(cache, map_location="cpu", weights_only=True)
        done = {int(i): (p, r) for i, p, r in zip(state["index"].tolist(), state["placed"], state["rot"])}
    todo = [i for i in indices if i not in done]
    for i in tqdm(todo, desc="placements", disable=not progress or not todo):
        done[i] = placement(split.observation(i), template)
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


def train_deformnet(
    data: str | os.PathLike | Sequence[str | os.PathLike],
    out: str | os.PathLike,
    *,
    epochs: int = 10,
    encoder: str = "small",
    modalities: tuple[str, ...] = ("rgb", "depth", "normals"),
    batch_size: int = 32,
    lr: float = 1e-3,
    weights: DeformLossWeights = PAPER_DEFORM_WEIGHTS,
    use_fourier: bool = True,
    val_fraction: float = 0.05,
    val_data: str | os.PathLike | None = None,
    max_samples: int | None = None,
    device: str = "cpu",
    bf16: bool = False,
    channels_last: bool = False,
    seed: int = 0,
    relative_to: str = "placement",
    init: str | os.PathLike | None = None,
    progress: bool = True,
) -> dict:
    """Train (or resume training of) DeformNet; returns the history and the best validation error.

    Args:
        data: a split folder made by ``sft generate`` (training pairs), or several (same template and
            image size; e.g. ``paper`` and ``folds`` pairs mixed).
        out: output folder (checkpoints, history, loss curve).
        val_data: a separate validation split; else the last ``val_fraction`` of each split is held out.
        max_samples: use only the first N training pairs of each split.
        bf16: bfloat16 autocast for the forward pass (2-2.5x faster on CPUs with AMX).
        init: start from this checkpoint's weights and config (fine-tuning; a fresh optimizer and
            schedule). Ignored when ``out`` already holds a run to resume.
    """
    from tqdm import tqdm

    from sft.data import load_split
    from sft.data.dataset import ClothDataset

    world, rank = _dist()
    torch.manual_seed(seed)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    datas = [data] if isinstance(data, (str, os.PathLike)) else list(data)
    if not datas:
        raise InputError("no training split given")
    # A split still being generated can be trained on: only its finished samples are used.
    splits = [load_split(d, allow_incomplete=True) for d in datas]
    split, template = splits[0], splits[0].template
    for d, s in zip(datas[1:], splits[1:]):
        if template_signature(s.template) != template_signature(template):
            raise InputError(f"{d}: uses another template than {datas[0]}")
        if list(s.meta["image_size"]) != list(split.meta["image_size"]):
            raise InputError(f"{d}: image size {s.meta['image_size']} differs from {datas[0]}'s {split.meta['image_size']}")
    # Per split: its finished samples, the last val_fraction held out (unless a validation split is given).
    train_parts, val_parts = [], []
    for d, s in zip(datas, splits):
        done = np.nonzero(np.concatenate([np.asarray(p["done"]).reshape(-1) for p in s.parts]) != 0)[0].tolist()
        if max_samples is not None:
            done = done[: int(max_samples)]
        n = len(done)
        if n < (1 if val_data is not None else 2):
            raise InputError(f"{d}: only {n} finished samples; at least 2 are needed to train and validate")
        n_val = 0 if val_data is not None else max(1, int(round(val_fraction * n)))
        train_parts.append(done[: n - n_val])
        val_parts.append(done[n - n_val:])
        if not train_parts[-1]:
            raise InputError(f"{d}: not enough samples to train ({n})")
    if val_data is not None:
        val_split = load_split(val_data)
        if template_signature(val_split.template) != template_signature(template):
            raise InputError(f"{val_data}: validation split uses another template than {datas[0]}")
    train_idx = [i for part in train_parts for i in part]
    height, width = split.meta["image_size"]
    stats = [depth_stats(s, part[: max(1, 200 // len(splits))]) for s, part in zip(splits, train_parts)]
    offset, scale = float(np.mean([m for m, _ in stats])), float(np.mean([sd for _, sd in stats]))
    data_names = str(datas[0]) if len(datas) == 1 else [str(d) for d in datas]
    config = DeformNetConfig(num_verts=template.num_verts, image_size=(height, width), encoder=encoder,
                             modalities=tuple(modalities), use_fourier=use_fourier, depth_offset=offset, depth_scale=scale,
                             output_scale=float(template.shorter_side), relative_to=relative_to,
                             extra={"loss_weights": asdict(weights), "data": data_names, "train_samples": len(train_idx)})
    dev = torch.device(device)
    if init is not None and not (out / "last.pt").exists():
        from sft.learned.checkpoint import load_model

        model = load_model(init, template)  # refuses another template
        config = model.config
        config.extra = {**config.extra, "init": str(init), "data": data_names, "train_samples": len(train_idx)}
        model = model.to(dev).train()
    else:
        model = DeformNet(config, template.uvs).to(dev)

    def optimizer(m):
        """AdamW with a cosine decay over the epochs."""
        o = torch.optim.AdamW(m.parameters(), lr=lr, weight_decay=1e-4)
        return o, torch.optim.lr_scheduler.LambdaLR(o, lambda e: 0.5 * (1 + math.cos(math.pi * min(e, epochs) / max(epochs, 1))))

    opt, sched = optimizer(model)
    history: list[dict] = []
    start_epoch, best = 0, math.inf
    last = out / "last.pt"
    if last.exists():
        state = load_checkpoint(last)
        if state["config"]["num_verts"] != config.num_verts or state["config"]["encoder"] != encoder:
            raise InputError(f"{last}: a run with other settings is in {out}; use another --out")
        config = DeformNetConfig(**state["config"])
        model = DeformNet(config, template.uvs).to(dev)
        model.load_state_dict(state["state_dict"])
        opt, sched = optimizer(model)
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        start_epoch, history = int(state["epoch"]), list(state["history"])
        best = min((h["val_vertex_error"] for h in history), default=math.inf)
    if channels_last:  # after a resume too: the model is rebuilt there
        model = model.to(memory_format=torch.channels_last)
    net = torch.nn.parallel.DistributedDataParallel(model) if world > 1 else model

    show = progress and rank == 0

    def shared_placements(split_data, indices, cache):
        """Rank 0 computes (and caches) the placements; the other ranks wait and read its cache."""
        if world == 1:
            return _placements(split_data, indices, template, config.relative_to, cache, show)
        if rank == 0:
            _placements(split_data, indices, template, config.relative_to, cache, show)
        torch.distributed.barrier()
        return _placements(split_data, indices, template, config.relative_to, cache, False)

    train_sets, val_sets = [], []
    for k, (s, tr, va) in enumerate(zip(splits, train_parts, val_parts)):
        # One cache per split (the first keeps the single-split name, so older runs resume).
        cache = out / ("placements.pt" if k == 0 else f"placements-{k}.pt")
        placed = shared_placements(s, tr + va, cache)
        train_sets.append(_PlacedDataset(ClothDataset(s), tr, placed))
        if va:
            val_sets.append(_PlacedDataset(ClothDataset(s), va, placed))
    if val_data is not None:
        val_idx = list(range(len(val_split)))
        val_sets = [_PlacedDataset(ClothDataset(val_split), val_idx,
                                   shared_placements(val_split, val_idx, out / "placements-val.pt"))]
    train_set = train_sets[0] if len(train_sets) == 1 else torch.utils.data.ConcatDataset(train_sets)
    val_set = val_sets[0] if len(val_sets) == 1 else torch.utils.data.ConcatDataset(val_sets)
    sampler = torch.utils.data.distributed.DistributedSampler(train_set, seed=seed) if world > 1 else None
    gen = torch.Generator().manual_seed(seed)
    faces, uvs, rest = template.faces.to(dev), template.uvs.to(dev), template.verts.to(dev)

    def batches(dataset, shuffle, epoch):
        if sampler is not None:
            sampler.set_epoch(epoch)
        # Training drops a last partial batch (batch norm cannot train on one sample) unless it is the only one.
        drop = shuffle and len(dataset) > batch_size * world
        return torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=shuffle and sampler is None,
                                           sampler=sampler if shuffle else None, generator=gen, drop_last=drop)

    def forward(b):
        rgb, depth, normals = (b[k].to(dev) for k in ("rgb", "depth", "normals"))
        if channels_last:
            rgb, depth, normals = (x.contiguous(memory_format=torch.channels_last) for x in (rgb, depth, normals))
        with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=bf16):
            disp = net(rgb, depth, normals)
        return b["placed"].to(dev) + torch.einsum("bij,bvj->bvi", b["rot"].to(dev), disp.float())

    for epoch in range(start_epoch, epochs):
        t0 = time.perf_counter()
        net.train()
        sums: dict[str, float] = {}
        count = 0
        loader = batches(train_set, True, epoch)
        bar = tqdm(loader, desc=f"epoch {epoch + 1}/{epochs}", disable=not progress or rank != 0, unit="batch")
        for b in bar:
            pred = forward(b)
            losses = deformnet_losses(pred, b["verts"].to(dev), faces, uvs, rest, weights)
            opt.zero_grad(set_to_none=True)
            losses["total"].backward()
            opt.step()
            k = len(b["verts"])
            count += k
            for name, v in losses.items():
                sums[name] = sums.get(name, 0.0) + float(v.detach()) * k
            bar.set_postfix(loss=f"{sums['total'] / count:.4g}")
        sched.step()
        net.eval()
        errs = []
        with torch.no_grad():
            for b in batches(val_set, False, epoch):
                errs.append((forward(b) - b["verts"].to(dev)).norm(dim=-1).mean(-1).cpu())
        val_err = float(torch.cat(errs).mean())
        record = {"epoch": epoch + 1, **{f"train_{k}": v / max(count, 1) for k, v in sums.items()},
                  "val_vertex_error": val_err, "seconds": time.perf_counter() - t0, "lr": opt.param_groups[0]["lr"]}
        history.append(record)
        if rank == 0:
            if val_err < best:
                best = val_err
                save_checkpoint(out / "best.pt", model, template, epoch=epoch + 1, history=history)
            save_checkpoint(last, model, template, epoch=epoch + 1, history=history, optimizer=opt.state_dict(),
                            scheduler=sched.state_dict())
            atomic_write_json(out / "history.json", history)
            _loss_curve(history, out / "loss_curve.png")
            if progress:
                print(f"epoch {epoch + 1}: train loss {record['train_total']:.4g}, val vertex error {val_err:.4f} ({record['seconds']:.0f} s)")
    return {"history": history, "best_val_vertex_error": best, "out": str(out)}


def _loss_curve(history: list[dict], path: Path) -> None:
    from sft.plotting import new_figure, save_png

    fig, ax = new_figure(1, 2, figsize=(9, 3.2))
    e = [h["epoch"] for h in history]
    ax[0].semilogy(e, [h["train_total"] for h in history], "o-")
    ax[0].set(xlabel="epoch", ylabel="train loss", title="training loss")
    ax[1].plot(e, [h["val_vertex_error"] for h in history], "o-", color="C1")
    ax[1].set(xlabel="epoch", ylabel="mean vertex error", title="validation")
    fig.tight_layout()
    save_png(fig, path, dpi=100)
