"""`sft bench`: every method on the same samples, per-sample records, summary, report and figures.

Outputs in ``out``:

- ``samples.jsonl``: one JSON line per (method, sample) with every metric, or the error message if
  the method raised or failed. A stopped run resumes: pairs already recorded are skipped. A line
  cut short by a crash is ignored on reading (and redone).
- ``estimates/<method>/<index>.npy``: the estimated vertices (for figures and later analysis).
- ``results.json``: per method and metric the mean, std, median and 90th percentile over the
  successful samples, failures, wall time per sample, plus library versions, git revision, threads,
  the template's number of ``symmetries`` and the ``headline`` metric: ``symmetric_vertex_error``
  when the template has relabellings that its look cannot tell apart (a plain cloth: the
  ``plain`` protocol), else ``mean_vertex_error`` (the two are then equal). Both errors are
  always recorded.
- ``results.csv`` and ``report.md`` (the table and the four figures).
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import subprocess
import time
import traceback
import warnings
from pathlib import Path

import numpy as np
import torch

from sft.io import atomic_save_npy, atomic_write_json, atomic_write_text

__all__ = ["run_bench", "summarize", "read_records", "headline_metric"]

# Metrics shown in the table, in order (all are in `samples.jsonl`).
TABLE_METRICS = (
    "mean_vertex_error", "mean_vertex_error_fraction", "symmetric_vertex_error", "symmetric_vertex_error_fraction",
    "visible_vertex_error", "occluded_vertex_error", "max_vertex_error", "chamfer", "hausdorff", "normal_angle_deg", "edge_stretch_mean", "depth_mae",
    "mask_iou", "rgb_ssim",
)


def headline_metric(symmetries: int) -> str:
    """The error a benchmark leads with on a template with ``symmetries`` relabellings
    (:meth:`sft.template.Template.symmetries`): the symmetric one when there is more than the
    identity, since the raw error then also counts a labelling that the images cannot show."""
    return "symmetric_vertex_error" if symmetries > 1 else "mean_vertex_error"


def _git_revision() -> str | None:
    try:
        root = Path(__file__).resolve().parents[2]
        out = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5)
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5).stdout.strip()
        return (out.stdout.strip() + ("+dirty" if dirty else "")) or None
    except (OSError, subprocess.SubprocessError):
        return None


def _clean(value):
    """JSON has no NaN: write null."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    return value


def read_records(path: Path) -> list[dict]:
    """Records of ``samples.jsonl``; a torn last line (crash mid-write) is skipped."""
    records = []
    if path.is_file():
        for line in path.read_text().splitlines():
            try:
                records.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return records


def _check_simulator(data, meta: dict) -> None:
    """Warn when the split was made with another MuJoCo than the one installed: the simulation
    changes between versions, so its figures compare only with figures on data of its own version."""
    from importlib.metadata import PackageNotFoundError, version

    made_with = (meta.get("versions") or {}).get("mujoco")
    try:
        installed = version("mujoco")
    except PackageNotFoundError:
        return
    if made_with is not None and made_with != installed:
        warnings.warn(f"{data} was made with MuJoCo {made_with} and this is MuJoCo {installed}: the same seeds give "
                      f"other samples there, so its figures compare only with figures on data of MuJoCo {made_with}",
                      stacklevel=3)


def _drop_torn_line(path: Path) -> None:
    """Cut a last line that a crash left without its newline, so appends start on a fresh line."""
    if not path.is_file():
        return
    data = path.read_bytes()
    if data and not data.endswith(b"\n"):
        keep = data.rfind(b"\n") + 1
        with open(path, "r+b") as fh:
            fh.truncate(keep)


def _append_record(path: Path, record: dict) -> None:
    line = json.dumps(_clean(record)) + "\n"
    with open(path, "a", encoding="utf-8") as fh:
        fh.write(line)
        fh.flush()
        os.fsync(fh.fileno())


# ------------------------------------------------------------------------- one (method, sample)
class _Evaluator:
    """Fits one (method, sample) and measures it; ``view`` is how the protocol shows the samples
    (``depth_only``, ``sensor``: see :class:`~sft.eval.protocols.Protocol`)."""

    def __init__(self, data: str, settings: dict, hausdorff: bool, view: dict | None = None):
        from sft.data import load_split

        self.split = load_split(data, allow_incomplete=True)
        self.settings = settings
        self.hausdorff = hausdorff
        self.depth_only = bool((view or {}).get("depth_only", False))
        self.sensor = (view or {}).get("sensor")
        self._cache: tuple[int, object] | None = None

    def _sample(self, index: int):
        """``(obs, truth, face_ids, template, error, exact)``: what the methods see of sample ``index``
        and its truth in that observation's frame (``error``: why the sensor's frame could not be
        prepared, else None; ``exact``: the exact ``(observation, truth)``, which the sensor
        protocol fits too)."""
        if self._cache is None or self._cache[0] != index:
            from sft.errors import InputError
            from sft.render.raycast import raycast

            template = self.split.template_at(index)
            exact = self.split.observation(index), self.split.verts(index)
            if self.depth_only:
                exact = exact[0].without_rgb(), exact[1]
            (obs, truth), error = exact, None
            if self.sensor is not None:
                from sft.eval.sensor import sensor_observation

                try:
                    obs, truth, _ = sensor_observation(self.split, index, self.sensor)
                    if self.depth_only:
                        obs = obs.without_rgb()
                except InputError as exc:
                    error = f"the sensor frame could not be prepared: {exc}"
            face_ids = raycast(truth, template.faces, obs.camera).face_ids
            self._cache = (index, (obs, truth, face_ids, template, error, exact))
        return self._cache[1]

    def _exact_errors(self, method: str, template, exact) -> dict:
        """The method's errors on the sample's ``exact`` ``(observation, truth)`` (the sensor
        protocol's reference)."""
        from sft.eval.metrics import evaluate
        from sft.pipeline import registry

        obs, truth = exact
        result = registry.fit(obs, template, method=method, settings=self.settings.get(method))
        if not result.success:
            return {}
        m = evaluate(result.vertices.detach().cpu().float(), truth, template, hausdorff=False)
        return {"exact_mean_vertex_error": m["mean_vertex_error"], "exact_symmetric_vertex_error": m["symmetric_vertex_error"]}

    def __call__(self, job: tuple[str, int]) -> tuple[dict, np.ndarray | None]:
        from sft.pipeline import registry
        from sft.eval.metrics import evaluate

        method, index = job
        obs, truth, face_ids, template, error, exact = self._sample(index)
        record = {"method": method, "index": index}
        start = time.perf_counter()
        if self.sensor is not None:
            try:
                record.update(self._exact_errors(method, template, exact))
            except Exception as exc:  # noqa: BLE001  (recorded, as for the sensor's fit)
                record["exact_error"] = f"{type(exc).__name__}: {exc}"
            record["exact_seconds"] = time.perf_counter() - start
            start = time.perf_counter()
        if error is not None:
            record.update(success=False, error=error, seconds=0.0)
            return record, None
        try:
            result = registry.fit(obs, template, method=method, settings=self.settings.get(method))
        except Exception as exc:  # a method that raises on one sample must not stop the benchmark
            record.update(success=False, error=f"{type(exc).__name__}: {exc}", traceback=traceback.format_exc(limit=3))
            record["seconds"] = time.perf_counter() - start
            return record, None
        record["seconds"] = time.perf_counter() - start
        record.update(success=bool(result.success), message=result.message)
        if not result.success:
            record["error"] = result.message
            return record, None
        verts = result.vertices.detach().cpu().float()
        if not torch.isfinite(verts).all():
            record.update(success=False, error="the estimate holds NaN or inf")
            return record, None
        record.update(evaluate(verts, truth, template, obs=obs, face_ids=face_ids, hausdorff=self.hausdorff))
        return record, verts.numpy()


_EVALUATOR: _Evaluator | None = None


def _init(data: str, settings: dict, hausdorff: bool, view: dict | None) -> None:
    global _EVALUATOR
    torch.set_num_threads(1)
    _EVALUATOR = _Evaluator(data, settings, hausdorff, view)


def _job(job):
    return _EVALUATOR(job)


# ------------------------------------------------------------------------- the run
def run_bench(
    data: str | os.PathLike,
    *,
    methods: list[str],
    out: str | os.PathLike,
    limit: int | None = None,
    workers: int = 1,
    settings: dict | None = None,
    protocol: dict | None = None,
    hausdorff: bool = True,
    figure_samples: int = 3,
    progress: bool = True,
    report: str | os.PathLike | None = None,
    command: str | None = None,
    speed: str = "default",
) -> dict:
    """Run ``methods`` on the first ``limit`` samples of the split ``data``; returns the summary.

    Args:
        data: a split folder made by ``sft generate`` (``DIR/test``).
        methods: registry names.
        out: output folder (resumed when it holds earlier records of the same data).
        limit: number of samples (from index 0); all when None.
        workers: processes; 1 runs here.
        settings: ``{method: settings}`` (each a settings object or a mapping of its fields); a
            method left out runs with its defaults. Recorded in ``run.json`` and ``results.json``;
            resuming with other settings is refused.
        protocol: the protocol's settings, recorded in the summary.
        hausdorff: compute the Hausdorff distance (pymeshlab; the slowest metric).
        figure_samples: samples shown in the render grid.
        report: where to write the markdown report (default ``out/report.md``); figure links are
            relative to it, so a report in ``docs/`` shows figures kept under ``docs/results/``.
        command: the command line that made the results, written at the top of the report.
        speed: the speed preset (:data:`~sft.pipeline.registry.SPEEDS`) of the methods that have it
            and are not given ``settings``. The summary records per method the preset its settings
            are (:func:`~sft.pipeline.registry.speed_of`; None: changed by hand).
    """
    from tqdm import tqdm

    from sft.pipeline.registry import available_methods
    from sft.data import load_split

    from sft.errors import InputError
    from sft.pipeline.registry import device_of, method_settings, preset_for, speed_of

    available = available_methods()
    unknown = [m for m in methods if m not in available]
    if unknown or not methods:
        raise InputError(f"unknown method(s) {unknown}; available: {', '.join(available)}")
    if workers < 1:
        raise InputError(f"workers must be >= 1, got {workers}")
    given = settings or {}
    settings = {m: method_settings(m, given.get(m), speed=preset_for(m, speed) if m not in given else "default")
                for m in methods}
    depth_only = bool((protocol or {}).get("depth_only", False))
    view = {"depth_only": depth_only, "sensor": (protocol or {}).get("sensor")}
    split = load_split(data, allow_incomplete=True)
    count = len(split) if limit is None else min(int(limit), len(split))
    if count <= 0:
        raise InputError(f"limit must be positive, got {limit}")
    missing = int((np.asarray(split.field("done"))[:count] == 0).sum())
    if missing:
        raise InputError(f"{data}: {missing} of the first {count} samples are not made yet; finish `sft generate` first")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    jsonl = out / "samples.jsonl"
    run_info = {"data": str(Path(data).resolve()), "data_meta": {k: split.meta.get(k) for k in ("split", "count", "preset", "texture", "seed")}}
    _check_simulator(data, split.meta)
    if depth_only:
        run_info["data_meta"]["depth_only"] = True
    if view["sensor"] is not None:
        run_info["data_meta"]["sensor"] = view["sensor"]
    info_path = out / "run.json"
    wanted = {m: s.to_dict() for m, s in settings.items()}
    if info_path.is_file():
        before = json.loads(info_path.read_text())
        if before["data_meta"] != run_info["data_meta"]:
            raise InputError(f"{out}: holds results of another dataset; choose another --out")
        changed = sorted(m for m in methods if m in before.get("settings", {}) and before["settings"][m] != wanted[m])
        if changed:
            raise InputError(f"{out}: holds results of {', '.join(changed)} with other settings; choose another --out")
        wanted = {**before.get("settings", {}), **wanted}
    run_info["settings"] = wanted
    atomic_write_json(info_path, {**run_info, "schema_version": 1})

    _drop_torn_line(jsonl)
    done = {(r["method"], r["index"]) for r in read_records(jsonl)}
    jobs = [(m, i) for i in range(count) for m in methods if (m, i) not in done]
    bar = tqdm(total=count * len(methods), initial=count * len(methods) - len(jobs), unit="fit", disable=not progress)
    start = time.perf_counter()

    def store(record, verts):
        _append_record(jsonl, record)
        if verts is not None:
            atomic_save_npy(out / "estimates" / record["method"] / f"{record['index']:05d}.npy", verts)
        bar.update()

    if workers == 1 or len(jobs) <= 1:
        evaluator = _Evaluator(str(data), settings, hausdorff, view)
        for job in jobs:
            store(*evaluator(job))
    else:
        ctx = mp.get_context("spawn")
        with ctx.Pool(workers, initializer=_init, initargs=(str(data), settings, hausdorff, view)) as pool:
            for record, verts in pool.imap(_job, jobs, chunksize=1):
                store(record, verts)
    bar.close()

    records = [r for r in read_records(jsonl) if r["index"] < count and r["method"] in methods]
    summary = summarize(records, methods)
    for m in methods:
        summary["methods"][m]["settings"] = wanted[m]
        summary["methods"][m]["speed"] = speed_of(m, settings[m])
        summary["methods"][m]["device"] = device_of(settings[m])
    symmetries = int(split.template_at(0).symmetries().shape[0])
    summary.update(
        headline=headline_metric(symmetries), symmetries=symmetries,
        data=run_info["data"], data_meta=run_info["data_meta"], protocol=protocol, samples=count,
        wall_seconds_this_run=time.perf_counter() - start, workers=workers,
        threads={"torch": torch.get_num_threads(), "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS")},
        git_revision=_git_revision(),
    )
    from sft.versions import library_versions

    summary["versions"] = library_versions()
    summary["data_versions"] = split.meta.get("versions")  # what the split was made with (MuJoCo's among them)
    summary["schema_version"] = 1  # of sft/schemas/bench-results.schema.json
    atomic_write_json(out / "results.json", _clean(summary))
    _write_csv(out / "results.csv", summary, methods)
    from sft.eval.figures import write_figures

    figures = write_figures(out, split, records, methods, samples=list(range(min(figure_samples, count))))
    report_path = Path(report) if report is not None else out / "report.md"
    rel = os.path.relpath(out.resolve(), report_path.parent.resolve())
    _write_report(report_path, summary, methods, {t: f"{rel}/{name}" if rel != "." else name for t, name in figures.items()}, command)
    return summary


def summarize(records: list[dict], methods: list[str]) -> dict:
    """Statistics per method and metric over successful records."""
    per_method = {}
    for method in methods:
        rows = [r for r in records if r["method"] == method]
        ok = [r for r in rows if r.get("success")]
        stats = {}
        for metric in TABLE_METRICS + ("occluded_fraction", "exact_mean_vertex_error", "exact_symmetric_vertex_error"):
            values = np.array([r[metric] for r in ok if r.get(metric) is not None], dtype=np.float64)
            if values.size:
                stats[metric] = {"mean": float(values.mean()), "std": float(values.std()), "median": float(np.median(values)),
                                 "p90": float(np.percentile(values, 90)), "n": int(values.size)}
        seconds = np.array([r["seconds"] for r in rows], dtype=np.float64)
        failures = [{"index": r["index"], "error": r.get("error")} for r in rows if not r.get("success")]
        per_method[method] = {
            "samples": len(rows), "succeeded": len(ok), "failed": len(failures), "failures": failures[:50],
            "seconds_per_sample": float(seconds.mean()) if seconds.size else None, "metrics": stats,
        }
        both = [r for r in ok if r.get("exact_mean_vertex_error") is not None]
        if both:  # the sensor protocol: the error through the camera against the exact observation's
            sensor = float(np.mean([r["mean_vertex_error"] for r in both]))
            exact = float(np.mean([r["exact_mean_vertex_error"] for r in both]))
            per_method[method]["ratio_to_exact"] = {"sensor": sensor, "exact": exact, "ratio": sensor / exact, "n": len(both)}
    return {"methods": per_method}


def _fmt(stat: dict | None, key: str = "mean") -> str:
    if not stat:
        return "-"
    return f"{stat[key]:.4f}"


def _write_csv(path: Path, summary: dict, methods: list[str]) -> None:
    header = ["method", "samples", "failed", "seconds_per_sample"] + [f"{m}_{s}" for m in TABLE_METRICS for s in ("mean", "std")]
    lines = [",".join(header)]
    for method in methods:
        s = summary["methods"][method]
        row = [method, str(s["samples"]), str(s["failed"]), f"{s['seconds_per_sample']:.4f}" if s["seconds_per_sample"] is not None else ""]
        for m in TABLE_METRICS:
            stat = s["metrics"].get(m)
            row += [f"{stat['mean']:.6g}", f"{stat['std']:.6g}"] if stat else ["", ""]
        lines.append(",".join(row))
    atomic_write_text(path, "\n".join(lines) + "\n")


def _write_report(path: Path, summary: dict, methods: list[str], figures: dict[str, str], command: str | None = None) -> None:
    cols = ("mean_vertex_error", "mean_vertex_error_fraction", "symmetric_vertex_error", "visible_vertex_error",
            "occluded_vertex_error",
            "chamfer", "hausdorff", "normal_angle_deg", "mask_iou", "rgb_ssim")
    meta = summary["data_meta"]
    lines = ["# Benchmark report", ""]
    if command:
        lines += ["Produced by:", "", "```bash", command, "```", ""]
    lines += [
        f"Data: `{summary['data']}` ({meta.get('split')}, preset {meta.get('preset')}, texture {meta.get('texture')}, "
        f"seed {meta.get('seed')}); {summary['samples']} samples; git {summary.get('git_revision') or 'unknown'}; "
        f"threads {summary['threads']}.", "",
        "Mean over samples (std in brackets); errors in template units; `fraction` is of the template's shorter side.", "",
        f"Headline error: `{summary.get('headline', 'mean_vertex_error')}`. The template has "
        f"{summary.get('symmetries', 1)} symmetr{'y' if summary.get('symmetries', 1) == 1 else 'ies'} (relabellings "
        "its look cannot tell apart, the identity included); `symmetric_vertex_error` is the error against the "
        "best of them, `mean_vertex_error` against the true labelling.", "",
        "| method | " + " | ".join(cols) + " | s/sample | failed |",
        "|---" * (len(cols) + 3) + "|",
    ]
    for method in methods:
        s = summary["methods"][method]
        cells = [f"{_fmt(s['metrics'].get(c))} ({_fmt(s['metrics'].get(c), 'std')})" for c in cols]
        sec = f"{s['seconds_per_sample']:.3f}" if s["seconds_per_sample"] is not None else "-"
        lines.append(f"| {method} | " + " | ".join(cells) + f" | {sec} | {s['failed']} |")
    lines.append("")
    for title, name in figures.items():
        lines += [f"## {title}", "", f"![{title}]({name})", ""]
    atomic_write_text(path, "\n".join(lines))
