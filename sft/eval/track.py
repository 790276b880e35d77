"""Benchmarking the tracker on sequences (what ``sft bench`` does on a split of sequences).

Each sequence of the split (``sft generate --sequence``, the ``track-*`` protocols) is tracked
from its first frame (:func:`sft.pipeline.track.track`); every ``every``-th frame is also fitted
on its own by each single-frame method named beside ``track`` (``hybrid``), so that the two are
compared on the same frames. Per sequence, one line of ``sequences.jsonl`` (a re-run resumes,
skipping the sequences already there); then ``results.json``, ``report.md`` and
``error_by_frame.png``.

Measures, per frame: the vertex error (and the error up to the template's symmetries), the
seconds (a re-initialised frame's counted apart), whether it was re-initialised. Per sequence:
the jitter, the mean vertex acceleration ``|v[t+1] - 2 v[t] + v[t-1]|`` of the estimate against the
truth's, and the ratio of the 95th percentile of its frame errors to their median.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import time
from pathlib import Path

import numpy as np
import torch

from sft.errors import InputError
from sft.io import atomic_write_json, atomic_write_text

__all__ = ["run_track_bench", "jitter", "error_spread", "summarize_sequences"]


def jitter(verts: torch.Tensor) -> float:
    """Mean vertex acceleration of a (T, V, 3) sequence, ``|v[t+1] - 2 v[t] + v[t-1]|`` over the
    vertices and the T - 2 inner frames (per frame squared, in the vertices' units); 0 for T < 3."""
    if verts.ndim != 3 or verts.shape[-1] != 3:
        raise ValueError(f"verts must have shape (T, V, 3), got {tuple(verts.shape)}")
    if verts.shape[0] < 3:
        return 0.0
    return float((verts[2:] - 2.0 * verts[1:-1] + verts[:-2]).norm(dim=-1).mean())


def error_spread(errors) -> float:
    """The 95th percentile of a sequence's (T,) per-frame errors over their median (a track whose
    error grows without bound has a large one); the median is floored at 1e-12."""
    errors = np.asarray(errors)
    return float(np.percentile(errors, 95) / max(np.median(errors), 1e-12))


class _SequenceRunner:
    def __init__(self, data: str, track_settings: dict, single: dict, every: int):
        from sft.data import load_split
        from sft.pipeline.track import TrackSettings

        self.split = load_split(data, allow_incomplete=True)
        self.track_settings = TrackSettings.from_dict(track_settings)
        self.single = single  # {method: settings dict}
        self.every = every

    def __call__(self, index: int) -> dict:
        from sft.eval.metrics import symmetric_vertex_errors, vertex_errors
        from sft.pipeline.registry import fit
        from sft.pipeline.track import track

        split = self.split
        template = split.template_at(index)
        symmetries = template.symmetries()
        truth = split.sequence_verts(index)
        frames = split.sequence(index)
        rows, estimates = [], []
        start = time.perf_counter()
        for k, result in enumerate(track(frames, template, self.track_settings)):
            err = float(vertex_errors(result.vertices, truth[k]).mean())
            sym = float(symmetric_vertex_errors(result.vertices, truth[k], symmetries)[0].mean())
            rows.append({"frame": k, "error": err, "symmetric_error": sym, "seconds": result.info["seconds"],
                         "reinitialised": bool(result.info["reinitialised"]), "evaluations": result.info["evaluations"],
                         "still": bool(result.info.get("still")), "prediction_iou": result.info.get("prediction_iou"),
                         "damping": result.info.get("damping"), "settled": bool(result.info.get("settled")),
                         "settling": bool(result.info.get("settling")), "rested": bool(result.info.get("rested")),
                         "repaired": bool(result.info.get("repaired")),
                         "reasons": result.info["reasons"], "silhouette_iou": result.info["quality"]["silhouette_iou"]})
            estimates.append(result.vertices)
        track_seconds = time.perf_counter() - start
        single = {}
        compared = [k for k in range(len(frames)) if k % self.every == self.every - 1]
        for method, settings in self.single.items():
            out = []
            for k in compared:
                t0 = time.perf_counter()
                fitted = fit(frames[k], template, method=method, settings=settings)
                err = float(vertex_errors(fitted.vertices, truth[k]).mean())
                sym = float(symmetric_vertex_errors(fitted.vertices, truth[k], symmetries)[0].mean())
                out.append({"frame": k, "error": err, "symmetric_error": sym, "seconds": time.perf_counter() - t0,
                            "success": bool(fitted.success)})
            single[method] = out
        return {
            "sequence": index, "frames": rows, "single": single, "track_seconds": track_seconds,
            "jitter": jitter(torch.stack(estimates)), "jitter_truth": jitter(truth),
            "p95_over_median": error_spread([r["error"] for r in rows]),
            "held": [bool(x) for x in np.asarray(split[index]["seq_held"])],
        }


_RUNNER: _SequenceRunner | None = None


def _init(*args) -> None:
    global _RUNNER
    torch.set_num_threads(1)
    _RUNNER = _SequenceRunner(*args)


def _job(index: int) -> dict:
    return _RUNNER(index)


def _stats(values) -> dict | None:
    a = np.asarray([v for v in values if v is not None and math.isfinite(v)], float)
    if a.size == 0:
        return None
    return {"mean": float(a.mean()), "median": float(np.median(a)), "p95": float(np.percentile(a, 95)),
            "max": float(a.max()), "count": int(a.size)}


def _shares(values) -> dict[str, float]:
    """``{value: share}`` of the values that are not None (the motion model's chosen dampings)."""
    values = [v for v in values if v is not None]
    return {f"{v:g}": values.count(v) / len(values) for v in sorted(set(values))} if values else {}


def summarize_sequences(records: list[dict], single_methods: list[str], headline: str = "error") -> dict:
    """The summary of :func:`run_track_bench`'s per-sequence records (see the module notes)."""
    frames = [f for r in records for f in r["frames"]]
    tracked = [f for f in frames if not f["reinitialised"]]
    settling = [f for f in frames if f.get("settled") or f.get("settling")]  # still frames: never re-initialised
    out: dict = {
        "sequences": len(records), "frames": len(frames),
        "track": {
            "error": _stats(f["error"] for f in frames),
            "symmetric_error": _stats(f["symmetric_error"] for f in frames),
            "ms_per_frame": _stats(1000.0 * f["seconds"] for f in tracked),
            "ms_per_refined_frame": _stats(1000.0 * f["seconds"] for f in tracked if not f.get("still")),
            "still_share": sum(bool(f.get("still")) for f in frames) / max(1, len(frames)),
            "settling_share": len(settling) / max(1, len(frames)),
            "ms_per_settling_frame": _stats(1000.0 * f["seconds"] for f in settling),
            "ms_per_reinitialised_frame": _stats(1000.0 * f["seconds"] for f in frames if f["reinitialised"]),
            "reinitialised_share": (sum(f["reinitialised"] and f["frame"] > 0 for f in frames)
                                    / max(1, sum(f["frame"] > 0 for f in frames))),
            "repaired_share": sum(bool(f.get("repaired")) for f in frames) / max(1, len(frames)),
            "evaluations_per_frame": _stats(f["evaluations"] for f in tracked),
            "damping_share": _shares(f.get("damping") for f in tracked if not f.get("still")),
            "jitter_ratio": _stats(r["jitter"] / max(r["jitter_truth"], 1e-12) for r in records),
            "jitter": _stats(r["jitter"] for r in records),
            "jitter_truth": _stats(r["jitter_truth"] for r in records),
            "p95_over_median": _stats(r["p95_over_median"] for r in records),
        },
        "single": {},
    }
    by_index: dict[int, list[float]] = {}
    for f in frames:
        by_index.setdefault(f["frame"], []).append(f[headline])
    out["track"]["error_by_frame"] = [float(np.mean(by_index[k])) for k in sorted(by_index)]
    for method in single_methods:
        pairs = [(s[headline], next(f[headline] for f in r["frames"] if f["frame"] == s["frame"]), s["seconds"])
                 for r in records for s in r["single"].get(method, [])]
        if not pairs:
            continue
        single_err = float(np.mean([p[0] for p in pairs]))
        track_err = float(np.mean([p[1] for p in pairs]))
        out["single"][method] = {
            "frames": len(pairs), "error": single_err, "track_error_same_frames": track_err,
            "track_over_single": track_err / max(single_err, 1e-12),
            "seconds": _stats(p[2] for p in pairs),
            "error_by_frame": {int(k): float(np.mean([s[headline] for r in records for s in r["single"][method]
                                                      if s["frame"] == k]))
                               for k in sorted({s["frame"] for r in records for s in r["single"].get(method, [])})},
        }
    return out


def _figure(path: Path, summary: dict, headline: str) -> None:
    from sft.eval.figures import save_figure
    from sft.plotting import new_figure

    fig, ax = new_figure(figsize=(6.5, 3.6))
    curve = summary["track"]["error_by_frame"]
    ax.plot(range(len(curve)), curve, label="track", color="C0")
    for i, (method, s) in enumerate(summary["single"].items()):
        ks = sorted(int(k) for k in s["error_by_frame"])
        ax.plot(ks, [s["error_by_frame"][k] for k in ks], "o--", label=f"{method} (each frame alone)", color=f"C{i + 1}")
    ax.set_xlabel("frame")
    ax.set_ylabel(f"mean {'symmetric ' if headline == 'symmetric_error' else ''}vertex error")
    ax.set_title(f"error against frame index ({summary['sequences']} sequences)")
    ax.legend()
    save_figure(fig, path)


def _report(summary: dict, command: str | None) -> str:
    t = summary["track"]

    def f(stat, key="mean", fmt="{:.4f}"):
        return "n/a" if not stat else fmt.format(stat[key])

    lines = [f"# Tracking benchmark: {summary['sequences']} sequences, {summary['frames']} frames", ""]
    if command:
        lines += [f"`{command}`", ""]
    lines += ["| measure | value |", "|---|---|",
              f"| mean vertex error per frame | {f(t['error'])} |",
              f"| p95 frame error / median, per sequence (mean) | {f(t['p95_over_median'], fmt='{:.2f}')} |",
              f"| ms per tracked frame, median | {f(t['ms_per_frame'], 'median', '{:.0f}')} |",
              f"| ms per tracked frame, p95 | {f(t['ms_per_frame'], 'p95', '{:.0f}')} |",
              f"| ms per refined frame (tracked, not still), median | {f(t['ms_per_refined_frame'], 'median', '{:.0f}')} |",
              f"| still frames (the last estimate kept) | {100 * t['still_share']:.1f}% |",
              f"| settling frames (the resting cloth refined), share and median ms | {100 * t['settling_share']:.1f}%, "
              f"{f(t['ms_per_settling_frame'], 'median', '{:.0f}')} |",
              f"| re-initialised frames (after the first) | {100 * t['reinitialised_share']:.1f}% |",
              f"| repaired frames (a poorly scored tracked estimate refined and kept) | {100 * t['repaired_share']:.1f}% |",
              f"| ms per re-initialised frame, median | {f(t['ms_per_reinitialised_frame'], 'median', '{:.0f}')} |",
              f"| jitter / truth's, mean over sequences | {f(t['jitter_ratio'], fmt='{:.2f}')} |", ""]
    for method, s in summary["single"].items():
        lines.append(f"On the {s['frames']} frames `{method}` also fitted alone: `{method}` {s['error']:.4f}, "
                     f"`track` {s['track_error_same_frames']:.4f} ({s['track_over_single']:.2f}x); `{method}` "
                     f"{s['seconds']['median']:.2f} s per frame (median).")
    lines += ["", "![error by frame](error_by_frame.png)", ""]
    return "\n".join(lines)


def run_track_bench(folder: str | os.PathLike, out: str | os.PathLike, *, track_settings=None,
                    single: dict | None = None, limit: int | None = None, every: int = 5, workers: int = 1,
                    progress: bool = True, command: str | None = None, protocol: dict | None = None) -> dict:
    """Track every sequence of the split ``folder`` and compare with single-frame fits.

    Args:
        folder: a split of sequences (``sft generate --sequence``).
        out: results folder (``sequences.jsonl``, ``results.json``, ``report.md``,
            ``error_by_frame.png``); a re-run with the same settings resumes.
        track_settings: :class:`~sft.pipeline.track.TrackSettings` (its defaults when None).
        single: ``{method: settings}`` of the single-frame methods fitted on every ``every``-th
            frame (frames ``every - 1``, ``2 every - 1``, ...); settings objects or None (defaults).
        limit: only the first ``limit`` sequences.
        workers: processes, one torch thread each; 1 runs here.

    Returns:
        the summary written to ``results.json``.

    Raises:
        InputError: a split without sequences, ``every`` < 1, or ``out`` holding a run with other
            settings.
    """
    from tqdm import tqdm

    from sft.data import load_split
    from sft.eval.bench import _append_record, _drop_torn_line, _git_revision, headline_metric, read_records
    from sft.pipeline.registry import method_settings
    from sft.pipeline.track import TrackSettings

    split = load_split(folder, allow_incomplete=True)
    if not split.is_sequence:
        raise InputError(f"{folder}: a split of single frames; the tracking benchmark needs sequences "
                         "(sft generate --sequence N, or --protocol track-paper)")
    if isinstance(every, bool) or not isinstance(every, int) or every < 1:
        raise InputError(f"every must be an integer >= 1, got {every!r}")
    if workers < 1:
        raise InputError(f"workers must be >= 1, got {workers}")
    ts = TrackSettings() if track_settings is None else track_settings
    if not isinstance(ts, TrackSettings):
        raise InputError(f"track_settings must be a TrackSettings, got {type(ts).__name__}")
    single_settings = {m: method_settings(m, s).to_dict() for m, s in (single or {}).items()}
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    config = {"data": str(Path(folder).resolve()), "track_settings": ts.to_dict(), "single": single_settings,
              "every": every}
    config_path = out / "config.json"
    if config_path.is_file():
        old = json.loads(config_path.read_text())
        if old != config:
            raise InputError(f"{out}: holds a tracking benchmark with other settings; choose another --out or remove it")
    else:
        atomic_write_json(config_path, config)
    records_path = out / "sequences.jsonl"
    _drop_torn_line(records_path)
    done = {r["sequence"] for r in read_records(records_path)}
    count = len(split) if limit is None else min(limit, len(split))
    made = np.asarray(split.field("done")) != 0
    todo = [i for i in range(count) if made[i] and i not in done]
    start = time.perf_counter()
    bar = tqdm(total=count, initial=count - len(todo), unit="sequence", disable=not progress)
    args = (str(folder), ts.to_dict(), single_settings, every)
    if workers == 1 or len(todo) <= 1:
        runner = _SequenceRunner(*args)
        for i in todo:
            _append_record(records_path, runner(i))
            bar.update()
    else:
        ctx = mp.get_context("spawn")
        with ctx.Pool(min(workers, len(todo)), initializer=_init, initargs=args) as pool:
            for record in pool.imap_unordered(_job, todo, chunksize=1):
                _append_record(records_path, record)
                bar.update()
    bar.close()
    records = sorted((r for r in read_records(records_path) if r["sequence"] < count), key=lambda r: r["sequence"])
    symmetries = int(split.template_at(0).symmetries().shape[0])
    # the benchmarks' one rule for the headline: the error up to the symmetries where there are several
    headline = "symmetric_error" if headline_metric(symmetries) == "symmetric_vertex_error" else "error"
    summary = {
        **summarize_sequences(records, list(single_settings), headline), "headline": headline,
        "protocol": protocol, "data": str(folder), "every": every, "workers": workers,
        "threads": {"torch": torch.get_num_threads(), "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS")},
        "wall_seconds_this_run": time.perf_counter() - start, "git": _git_revision(), "command": command,
        "track_settings": ts.to_dict(), "single_settings": single_settings,
    }
    if records:
        _figure(out / "error_by_frame.png", summary, headline)
    atomic_write_json(out / "results.json", summary)
    atomic_write_text(out / "report.md", _report(summary, command))
    return summary
