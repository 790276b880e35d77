"""Batch fits: does ``sft fit FOLDERS --workers 2`` use both cores?

Exports the first ``--count`` test samples of a protocol as observation folders, fits them all with
one worker and then with ``--workers`` workers (fresh output folders, same settings), and reports
the wall times and the ratio of the parallel wall time to the serial one divided by the worker
count (1.0: perfect; the target is at most 1.1).

    OMP_NUM_THREADS=1 python benchmarks/batch_fit.py --protocol paper --count 100 --workers 2 \\
        --set refine.iterations=60 --json benchmarks/results/batch_fit.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--protocol", default="paper")
    parser.add_argument("--data", default=None, help="where the protocol's data are kept (made if missing)")
    parser.add_argument("--count", type=int, default=100)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--method", default="hybrid")
    parser.add_argument("--set", dest="assignments", action="append", default=[], help="KEY=VALUE, as `sft fit --set`")
    parser.add_argument("--json", type=Path, required=True)
    args = parser.parse_args()

    import torch

    torch.set_num_threads(1)
    from sft.data import export_sample
    from sft.eval.protocols import get_protocol, protocol_data
    from sft.io import atomic_write_json
    from sft.pipeline.batch import fit_batch
    from sft.pipeline.registry import method_settings
    from sft.versions import library_versions

    settings = method_settings(args.method, overrides=args.assignments)
    root = protocol_data(get_protocol(args.protocol), args.data, limit=args.count, progress=False)
    work = Path(tempfile.mkdtemp(prefix="sft-batch-"))
    try:
        frames = work / "frames"
        for i in range(args.count):
            export_sample(root, i, frames / f"{i:05d}")
        runs = {}
        for workers in (1, args.workers):
            start = time.perf_counter()
            summary = fit_batch([frames], work / f"fits-{workers}", method=args.method, settings=settings,
                                workers=workers, progress=True)
            runs[workers] = {"wall_seconds": time.perf_counter() - start, "failed": summary["failed"],
                             "fit_seconds_sum": sum(r.get("seconds") or 0.0 for r in summary["frames"])}
        serial, parallel = runs[1]["wall_seconds"], runs[args.workers]["wall_seconds"]
        report = {
            "command": "OMP_NUM_THREADS=1 python benchmarks/batch_fit.py " + " ".join(
                [f"--protocol {args.protocol}", f"--count {args.count}", f"--workers {args.workers}",
                 f"--method {args.method}"] + [f"--set {a}" for a in args.assignments] + [f"--json {args.json}"]),
            "frames": args.count, "method": args.method, "settings": settings.to_dict(),
            "serial_wall_seconds": serial, "parallel_wall_seconds": parallel,
            "ratio_to_serial_over_workers": parallel / (serial / args.workers),
            "runs": {str(k): v for k, v in runs.items()},
            "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "torch_threads_per_worker": 1},
            "versions": library_versions(),
        }
        atomic_write_json(args.json, report)
        print(json.dumps({k: report[k] for k in ("serial_wall_seconds", "parallel_wall_seconds",
                                                 "ratio_to_serial_over_workers")}, indent=1))
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
