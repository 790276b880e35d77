"""Physical sanity and throughput of `sft generate` (issue: synthetic data).

Targets: on N samples of each preset, max edge stretch at rest <= 3 %, no vertex more than one flex
radius below the table, self-intersecting triangles in at most 1 % of samples; >= 1 settled,
rendered sample per second with 2 workers at 21 x 31 and 128 x 128; the same seed gives identical
bytes with 1 and 2 workers.

    OMP_NUM_THREADS=1 python benchmarks/data_generation.py --count 200 --workers 2 --out /tmp/sft-bench-data
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402

from sft.data import generate_split, load_split  # noqa: E402
from sft.data.storage import DATA_FIELDS  # noqa: E402
from sft.versions import library_versions  # noqa: E402
from sft.io import atomic_write_json  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--count", type=int, default=200)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--presets", default="paper,folds")
    parser.add_argument("--determinism-count", type=int, default=6, help="samples made with 1 and with 2 workers")
    parser.add_argument("--out", type=Path, default=Path("/tmp/sft-bench-data"))
    parser.add_argument("--json", type=Path, default=Path(__file__).parent / "results" / "data_generation.json")
    args = parser.parse_args()

    report = {"command": "OMP_NUM_THREADS=1 python benchmarks/data_generation.py " + " ".join(
        f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items() if k not in ("out", "json")),
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "omp_num_threads": os.environ["OMP_NUM_THREADS"]},
        "versions": library_versions(), "presets": {}}
    for preset in args.presets.split(","):
        out = args.out / preset
        shutil.rmtree(out, ignore_errors=True)
        start = time.perf_counter()
        meta = generate_split(out, split="test", count=args.count, preset=preset, workers=args.workers, seed=0)
        wall = time.perf_counter() - start
        q = meta["quality"]
        radius = q["radius"]
        report["presets"][preset] = {
            "samples": args.count,
            "workers": args.workers,
            "wall_seconds": wall,
            "samples_per_second": args.count / wall,
            "quality": q,
            "targets": {
                "max_edge_stretch<=0.03": q["max_edge_stretch"] <= 0.03,
                "no_vertex_below_-radius": q["min_z"] >= -radius,
                "self_intersecting_fraction<=0.01": q["fraction_self_intersecting"] <= 0.01,
                "samples_per_second>=1": args.count / wall >= 1.0,
            },
        }
        print(json.dumps({preset: report["presets"][preset]}, indent=2))

    # Determinism: the same seed with 1 and 2 workers gives identical bytes.
    det = {}
    for workers in (1, 2):
        out = args.out / f"det{workers}"
        shutil.rmtree(out, ignore_errors=True)
        generate_split(out, split="val", count=args.determinism_count, workers=workers, seed=3, progress=False)
        split = load_split(out / "val")
        det[workers] = {name: np.asarray(split.field(name)).tobytes() for name in DATA_FIELDS}
    report["determinism"] = {"samples": args.determinism_count,
                             "identical_with_1_and_2_workers": all(det[1][k] == det[2][k] for k in DATA_FIELDS)}
    print(json.dumps(report["determinism"]))
    atomic_write_json(args.json, report)
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
