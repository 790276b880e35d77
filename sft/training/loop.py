"""What the family and dense trainers share: opening the splits and their finished samples, the
cached inputs, the run's config and optimiser (fresh, from ``--init`` or resumed), one epoch, and
the atomic checkpoints a resume needs."""

from __future__ import annotations

import math

import numpy as np
import torch

from sft.errors import InputError

__all__ = ["optimizer_and_schedule", "finished_samples", "open_splits", "resume_state", "cached_inputs", "save_run",
           "shuffling_generator", "train_epoch", "training_sets", "run_config"]


def optimizer_and_schedule(model: torch.nn.Module, lr: float, epochs: int, *, state: dict | None = None,
                           init: torch.nn.Module | None = None) -> tuple[torch.optim.Optimizer, object, list[dict]]:
    """``(AdamW, cosine decay to 0 at epochs, history)`` for ``model``.

    With ``state`` (a ``last.pt`` to resume) the model, optimiser, schedule and history are
    restored from it; else, with ``init``, the model takes ``init``'s weights (a fresh optimiser).
    """
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda e: 0.5 * (1 + math.cos(math.pi * min(e, epochs) / epochs)))
    history: list[dict] = []
    if state is None and init is not None:
        model.load_state_dict(init.state_dict())
    if state is not None:
        model.load_state_dict(state["state_dict"])
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        history = list(state["history"])
    return opt, sched, history


def finished_samples(split, name, max_samples: int | None = None, *, minimum: int = 2) -> list[int]:
    """The indices of ``split``'s finished samples (the first ``max_samples`` of them).

    Raises:
        InputError: fewer than ``minimum``.
    """
    finished = np.flatnonzero(split.field("done") != 0).tolist()
    if max_samples is not None:
        finished = finished[:max_samples]
    if len(finished) < minimum:
        raise InputError(f"{name}: only {len(finished)} finished samples; at least {minimum} are needed")
    return finished


def open_splits(data) -> tuple[list, list]:
    """``(names, splits)`` of the training data: split folders or loaded splits (a camera's view of
    one, :meth:`~sft.data.dataset.SplitData.sensor_split`).

    Raises:
        InputError: none given, or a folder that is not a split.
    """
    import os

    from sft.data import load_split
    from sft.data.dataset import SplitData

    datas = [data] if isinstance(data, (str, os.PathLike)) else list(data)
    if not datas:
        raise InputError("no training split given")
    splits = [d if isinstance(d, SplitData) else load_split(d, allow_incomplete=True) for d in datas]
    return [s.name if isinstance(d, SplitData) else d for d, s in zip(datas, splits)], splits


def resume_state(out) -> dict | None:
    """What ``out/last.pt`` holds (a run to resume), or None."""
    from pathlib import Path

    last = Path(out) / "last.pt"
    return torch.load(last, map_location="cpu", weights_only=True) if last.exists() else None


def _write_torch(obj, path) -> None:
    import io

    from sft.io import atomic_write_bytes

    buf = io.BytesIO()
    torch.save(obj, buf)
    atomic_write_bytes(path, buf.getvalue())


def cached_inputs(path, indices: list[int], make, *, progress: bool, every: int = 500) -> dict:
    """``{index: make(index)}`` for every index, computed once and kept in ``path`` (written
    atomically every ``every`` new samples and at the end, so an interrupted run resumes)."""
    from pathlib import Path

    from tqdm import tqdm

    path = Path(path)
    done: dict = {}
    if path.exists():
        done = {int(k): v for k, v in torch.load(path, map_location="cpu", weights_only=True).items()}
    todo = [i for i in indices if i not in done]
    for n, i in enumerate(tqdm(todo, desc="inputs", disable=not progress or not todo, unit="sample")):
        done[i] = make(i)
        if (n + 1) % every == 0 or n + 1 == len(todo):
            _write_torch(done, path)
    return done


def save_run(out, state: dict, opt, sched, history: list[dict], best: bool, generator: torch.Generator | None) -> None:
    """Write ``best.pt`` (``state``, when ``best``), ``last.pt`` (``state`` with what a resume needs:
    the optimiser, the schedule and, with ``generator``, the shuffling's random state) and
    ``history.json``, each atomically."""
    from pathlib import Path

    from sft.io import atomic_write_json

    out = Path(out)
    if best:
        _write_torch(state, out / "best.pt")
    extra = {} if generator is None else {"generator": generator.get_state()}
    _write_torch({**state, "optimizer": opt.state_dict(), "scheduler": sched.state_dict(), **extra}, out / "last.pt")
    atomic_write_json(out / "history.json", history)


def shuffling_generator(seed: int, state: dict | None) -> torch.Generator:
    """The generator that shuffles and drops colour: seeded, or where a resumed run left it."""
    gen = torch.Generator().manual_seed(seed)
    if state is not None and "generator" in state:  # a resumed run goes on drawing where the stopped one was
        gen.set_state(state["generator"])
    return gen


def train_epoch(model: torch.nn.Module, opt, dataset, *, batch_size: int, generator: torch.Generator, collate,
                loss_fn, desc: str, progress: bool) -> float:
    """One shuffled pass over ``dataset``; returns the mean of the reported per-sample loss.

    ``loss_fn(batch)`` gives ``(reported (B,), objective)``: the per-sample loss to report and the
    scalar to minimise. ``collate(samples)`` makes a batch (it may draw from ``generator``).
    """
    from tqdm import tqdm

    model.train()
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=True, generator=generator,
                                         drop_last=len(dataset) > batch_size, collate_fn=collate)
    total, count = 0.0, 0
    bar = tqdm(loader, desc=desc, disable=not progress, unit="batch")
    for b in bar:
        reported, objective = loss_fn(b)
        opt.zero_grad(set_to_none=True)
        objective.backward()
        opt.step()
        total += float(reported.detach().sum())
        count += len(reported)
        bar.set_postfix(loss=f"{total / count:.4g}")
    return total / max(count, 1)


def training_sets(names, splits, *, max_samples: int | None, val_fraction: float, hold_out: bool, cache, dataset
                  ) -> tuple[list, list]:
    """``(training sets, held-out sets)``, one of each per split: its finished samples' inputs
    (``cache(split, indices, k)`` for split ``k``) wrapped by ``dataset(inputs, indices)``; with
    ``hold_out``, the last ``val_fraction`` of each split's samples (at least one) are held out."""
    train_sets, val_sets = [], []
    for k, (name, split) in enumerate(zip(names, splits)):
        finished = finished_samples(split, name, max_samples)
        n_val = max(1, int(round(val_fraction * len(finished)))) if hold_out else 0
        inputs = cache(split, finished, k)
        train_sets.append(dataset(inputs, finished[: len(finished) - n_val]))
        if n_val:
            val_sets.append(dataset(inputs, finished[-n_val:]))
    return train_sets, val_sets


def run_config(state: dict | None, init, net, config_cls, load):
    """``(model config, the init model or None)`` of a run: the resumed run's config, else the
    ``init`` checkpoint's (``load(init)``), else ``net``, else ``config_cls()``."""
    if state is not None:
        return config_cls(**state["config"]), None
    if init is not None:
        start = load(init)
        return start.config, start
    return (config_cls() if net is None else net), None
