"""One method on the same samples with two revisions of the code at once: error and seconds side by side.

The baseline revision is checked out into a temporary git worktree; the working tree is the other
side. Both run ``sft.eval.bench.run_bench`` (one worker, one torch thread each) as two processes
started together, so that on a 2-core machine each has a core and both see the same load: the
ratio of their times is fair where absolute seconds are not. Writes per-sample rows and per side the
mean and median error, median, p95 and mean seconds, the ratio of the median times and the largest
change of a sample's error. The two ``sft bench`` folders are kept under ``--out`` (a re-run
resumes them).

    python benchmarks/revision_ab.py --baseline HEAD --protocol paper --limit 50 \\
        --out /tmp/ab-paper --json benchmarks/results/NAME.json
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

_RUN = """
import sys, torch
torch.set_num_threads(1)
import sft
from sft.eval.bench import run_bench
from sft.pipeline.registry import method_settings
assert sft.__file__.startswith(sys.argv[1]), (sft.__file__, sys.argv[1])
settings = {sys.argv[5]: method_settings(sys.argv[5], None, sys.argv[6:])} if len(sys.argv) > 6 else None
run_bench(sys.argv[2], methods=[sys.argv[5]], out=sys.argv[3], limit=int(sys.argv[4]), workers=1, hausdorff=False,
          progress=False, figure_samples=0, settings=settings)
"""


def _rows(folder: Path, method: str) -> dict[int, dict]:
    from sft.eval.bench import read_records

    return {r["index"]: r for r in read_records(folder / "samples.jsonl") if r["method"] == method}


def _side(errors: np.ndarray, seconds: np.ndarray) -> dict:
    return {"mean_vertex_error": float(errors.mean()), "median_vertex_error": float(np.median(errors)),
            "seconds_median": float(np.median(seconds)), "seconds_p95": float(np.percentile(seconds, 95)),
            "seconds_mean": float(seconds.mean())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--baseline", default="HEAD", help="the git revision to compare the working tree with")
    parser.add_argument("--protocol", default="paper")
    parser.add_argument("--data", default=None, help="where the protocol's data are kept (made if missing)")
    parser.add_argument("--method", default="hybrid")
    parser.add_argument("--limit", type=int, default=50)
    parser.add_argument("--set", dest="assignments", action="append", default=[],
                        help="KEY=VALUE setting of the method on both sides (repeatable)")
    parser.add_argument("--out", type=Path, required=True, help="folder for the two sft bench runs")
    parser.add_argument("--json", type=Path, required=True)
    args = parser.parse_args()

    from sft.eval.bench import _git_revision
    from sft.eval.protocols import get_protocol, protocol_data
    from sft.io import atomic_write_json
    from sft.versions import library_versions

    root = Path(__file__).resolve().parents[1]
    data = protocol_data(get_protocol(args.protocol), args.data, limit=args.limit, progress=False)
    baseline = subprocess.run(["git", "rev-parse", args.baseline], cwd=root, capture_output=True, text=True, check=True).stdout.strip()
    args.out.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    with tempfile.TemporaryDirectory() as tmp:
        tree = Path(tmp) / "baseline"
        subprocess.run(["git", "worktree", "add", "--detach", str(tree), baseline], cwd=root, check=True, capture_output=True)
        try:
            sides = {"baseline": (tree, args.out / "baseline"), "this": (root, args.out / "this")}
            procs = [subprocess.Popen([sys.executable, "-c", _RUN, str(code / "sft"), str(data), str(folder), str(args.limit),
                                       args.method, *args.assignments], env={**env, "PYTHONPATH": str(code)}, cwd=tmp)
                     for code, folder in sides.values()]
            codes = [p.wait() for p in procs]
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(tree)], cwd=root, check=False, capture_output=True)
    if any(codes):
        raise SystemExit(f"a side failed (exit codes {codes})")
    a, b = _rows(args.out / "baseline", args.method), _rows(args.out / "this", args.method)
    keys = sorted(set(a) & set(b))
    ea, eb = (np.array([r[k]["mean_vertex_error"] for k in keys]) for r in (a, b))
    ta, tb = (np.array([r[k]["seconds"] for k in keys]) for r in (a, b))
    report = {
        "command": "python benchmarks/revision_ab.py " + " ".join(sys.argv[1:]),
        "method": args.method, "protocol": args.protocol, "settings": args.assignments, "samples": len(keys),
        "baseline_revision": baseline, "this_revision": _git_revision(),
        "how": "two processes at once, one torch thread and one benchmark worker each, on the same samples",
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform()}, "versions": library_versions(),
        "baseline": _side(ea, ta), "this": _side(eb, tb),
        "time_ratio_of_medians": float(np.median(tb) / np.median(ta)),
        "time_ratio_median_per_sample": float(np.median(tb / ta)),
        "largest_error_change": float(np.abs(ea - eb).max()),
        "rows": [{"index": k, "baseline_error": a[k]["mean_vertex_error"], "this_error": b[k]["mean_vertex_error"],
                  "baseline_seconds": a[k]["seconds"], "this_seconds": b[k]["seconds"]} for k in keys],
    }
    atomic_write_json(args.json, report)
    print(f"{args.method} on {args.protocol} first {len(keys)}: error {report['baseline']['mean_vertex_error']:.5f} -> "
          f"{report['this']['mean_vertex_error']:.5f}, median {report['baseline']['seconds_median']:.2f} s -> "
          f"{report['this']['seconds_median']:.2f} s ({report['time_ratio_of_medians']:.2f}x)")


if __name__ == "__main__":
    main()
