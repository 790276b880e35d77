"""Fitting many observation folders at once (``sft fit frames/* --out fits/``).

Each input folder is fitted into ``out/<its name>/`` exactly as ``sft fit FOLDER --out`` would
(an observation folder, or a camera's raw files). A folder whose ``result.json`` is already there is
skipped (unless ``overwrite``), so a stopped batch resumes. A frame that fails is recorded with its
reason and the others go on. ``out/summary.json`` and ``out/summary.csv`` list every frame.
"""

from __future__ import annotations

import csv
import io
import json
import multiprocessing as mp
import os
import time
import traceback
from collections.abc import Sequence
from pathlib import Path

from sft.errors import InputError
from sft.io import atomic_write_json, atomic_write_text

__all__ = ["fit_batch", "fit_inputs", "raw_camera_files", "is_fit_input", "SUMMARY_FIELDS"]

# The columns of summary.csv, in order (summary.json holds the same per frame, plus the settings).
SUMMARY_FIELDS = ("frame", "input", "out", "status", "method", "success", "quality", "seconds", "mean_vertex_error",
                  "message")


def raw_camera_files(folder: str | os.PathLike) -> tuple[Path | None, Path, Path] | None:
    """``(rgb, depth, intrinsics)`` when ``folder`` holds a camera's files rather than an observation
    (no camera pose: Open3D ``intrinsics.json``, or a ``camera.json`` without ``world_to_camera``);
    ``rgb`` is None when the folder has no ``rgb.png`` (a depth-only frame). None for an observation
    folder (or anything else, which :meth:`Observation.load` then reports).
    (:func:`sft.rgbd.io.camera_files`.)"""
    from sft.rgbd.io import camera_files

    return camera_files(folder)


def is_fit_input(folder: str | os.PathLike) -> bool:
    """Whether ``folder`` looks like something ``sft fit`` reads: a ``camera.json`` or an
    ``intrinsics.json`` beside a depth image."""
    folder = Path(folder)
    has_camera = (folder / "camera.json").is_file() or (folder / "intrinsics.json").is_file()
    return folder.is_dir() and has_camera and ((folder / "depth.png").is_file() or (folder / "depth.npy").is_file())


def fit_inputs(paths: Sequence[str | os.PathLike]) -> list[Path]:
    """The folders to fit: each path that is a fit input itself, or else, when some of its
    sub-folders are, all its sub-folders (one level down, sorted; hidden ones left out). Folders that
    are neither are kept, so that their fit fails with its own reason.

    Raises:
        InputError: no path given, or a path that does not exist.
    """
    if not paths:
        raise InputError("no observation folders given")
    out: list[Path] = []
    for p in map(Path, paths):
        if not p.exists():
            raise InputError(f"{p}: no such observation folder")
        if is_fit_input(p) or not p.is_dir():
            out.append(p)
            continue
        children = sorted(c for c in p.iterdir() if c.is_dir() and not c.name.startswith("."))
        out.extend(children if any(is_fit_input(c) for c in children) else [p])
    return out


def _frame_names(folders: list[Path]) -> list[str]:
    """One output name per folder: its name, made unique with a numeric suffix where two share one."""
    names, seen = [], {}
    for folder in folders:
        base = folder.resolve().name or "frame"
        seen[base] = seen.get(base, 0) + 1
        names.append(base if seen[base] == 1 else f"{base}-{seen[base]}")
    return names


def _record(frame: str, folder: Path, out: Path) -> dict:
    """The summary row of a finished fit, read from its result.json."""
    result = json.loads((out / "result.json").read_text())
    quality = result.get("quality")
    return {"frame": frame, "input": str(folder), "out": str(out), "status": "ok" if result.get("success") else "failed",
            "method": result.get("method"), "success": bool(result.get("success")),
            "quality": quality.get("quality") if isinstance(quality, dict) else None,
            "seconds": (result.get("info") or {}).get("seconds"), "mean_vertex_error": result.get("mean_vertex_error"),
            "message": result.get("message")}


def _fit_one(job: tuple) -> dict:
    """Fit one folder; never raises: a failure becomes the row's status and message."""
    from sft.pipeline.folder import fit_folder, fit_rgbd

    frame, folder, out, template, method, settings, camera_options, mask_from_depth = job
    start = time.perf_counter()
    row = {"frame": frame, "input": str(folder), "out": str(out), "method": method}
    try:
        raw = raw_camera_files(folder)
        if raw is not None:
            fit_rgbd(*raw, out, template=template, method=method, settings=settings, overwrite=True, **camera_options)
        else:
            fit_folder(folder, out, template=template, method=method, settings=settings, overwrite=True,
                       mask_from_depth=mask_from_depth, clean=camera_options.get("clean", True))
        return _record(frame, folder, out)
    except InputError as exc:
        row.update(status="input error", success=False, message=str(exc))
    except Exception as exc:  # a bug on one frame must not stop the batch; say it is one
        row.update(status="internal error", success=False, message=f"{type(exc).__name__}: {exc}",
                   traceback=traceback.format_exc(limit=4))
    row["seconds"] = time.perf_counter() - start
    return row


def _init_worker() -> None:
    import torch

    torch.set_num_threads(1)


def fit_batch(
    folders: Sequence[str | os.PathLike],
    out: str | os.PathLike,
    *,
    template=None,
    method: str = "hybrid",
    settings=None,
    workers: int = 1,
    overwrite: bool = False,
    camera_options: dict | None = None,
    mask_from_depth: bool = False,
    progress: bool = True,
) -> dict:
    """Fit every folder of :func:`fit_inputs` ``(folders)`` into ``out/<name>/``.

    Args:
        folders: observation folders or raw-camera folders, or parents of them.
        out: the batch's output folder; ``summary.json`` and ``summary.csv`` go there.
        template: a :class:`~sft.template.Template` or a mesh path (the default grid when None).
        method, settings: as for :func:`sft.fit` (settings checked before any fit).
        workers: processes, one torch thread each; 1 fits here, in this process.
        overwrite: fit again the frames already fitted (their ``result.json`` exists).
        camera_options: for the raw-camera frames, the keyword arguments of
            :func:`~sft.pipeline.folder.fit_rgbd` (``fit_scale``, ``metres_per_unit``, ``depth_scale``, ...).
        mask_from_depth: for the observation folders without ``mask.png``, take all valid depth as
            cloth instead of looking for a table (:func:`~sft.pipeline.folder.fit_folder`).

    Returns:
        The summary: ``frames`` (one row per folder, :data:`SUMMARY_FIELDS`), counts by status,
        ``failed`` (how many did not succeed), ``settings`` and ``wall_seconds``.

    Raises:
        InputError: no folders, a missing path, bad settings, ``workers`` < 1.
    """
    from tqdm import tqdm

    from sft.pipeline.registry import method_settings
    from sft.template import Template

    if not (isinstance(workers, int) and workers >= 1):
        raise InputError(f"workers must be an integer >= 1, got {workers!r}")
    resolved = method_settings(method, settings)
    inputs = fit_inputs(folders)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tmpl = Template.grid() if template is None else (template if isinstance(template, Template) else Template.load(template))
    names = _frame_names(inputs)
    rows: dict[int, dict] = {}
    jobs = []
    for i, (name, folder) in enumerate(zip(names, inputs)):
        target = out / name
        if not overwrite and (target / "result.json").is_file():
            rows[i] = {**_record(name, folder, target), "status_this_run": "skipped (already fitted)"}
        else:
            jobs.append((i, (name, folder, target, tmpl, method, resolved, dict(camera_options or {}), bool(mask_from_depth))))
    start = time.perf_counter()
    bar = tqdm(total=len(inputs), initial=len(rows), unit="frame", disable=not progress)
    if workers == 1 or len(jobs) <= 1:
        for i, job in jobs:
            rows[i] = _fit_one(job)
            bar.update()
    else:
        with mp.get_context("spawn").Pool(workers, initializer=_init_worker) as pool:
            for i, row in zip([i for i, _ in jobs], pool.imap(_fit_one, [job for _, job in jobs], chunksize=1)):
                rows[i] = row
                bar.update()
    bar.close()
    frames = [rows[i] for i in range(len(inputs))]
    counts: dict[str, int] = {}
    for row in frames:
        counts[row["status"]] = counts.get(row["status"], 0) + 1
    summary = {"out": str(out), "method": method, "settings": resolved.to_dict(), "frames": frames, "counts": counts,
               "failed": sum(not r.get("success") for r in frames), "fitted_this_run": len(jobs), "workers": workers,
               "wall_seconds": time.perf_counter() - start}
    atomic_write_json(out / "summary.json", summary)
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=SUMMARY_FIELDS, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    writer.writerows(frames)
    atomic_write_text(out / "summary.csv", buf.getvalue())
    return summary
