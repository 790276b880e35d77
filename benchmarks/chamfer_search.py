"""Nearest-neighbour search of the Chamfer term: KD-tree (SciPy) against the dense matmul search.

Both searches are timed interleaved in the same run (this machine is noisy: compare the ratio), on
the refinement's sizes (1,500 observed points, 1,200 face centroids) and larger, then a whole
`hybrid` refinement (200 steps, the shipped weights) on the first ``--samples`` `paper` test samples
with each search, interleaved too.

    OMP_NUM_THREADS=1 SFT_DATA=/tmp/sft-data python benchmarks/chamfer_search.py --samples 4 \
        --json benchmarks/results/chamfer_search.json
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch

import sft.geometry.chamfer as chamfer_module
from sft.versions import library_versions
from sft.geometry import chamfer_distance
from sft.io import atomic_write_json


def _time(fn, repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def search_timings(sizes: list[tuple[int, int]], repeats: int) -> list[dict]:
    rows = []
    g = torch.Generator().manual_seed(0)
    for n, m in sizes:
        x = torch.rand(1, n, 3, generator=g, requires_grad=True)
        y = torch.rand(1, m, 3, generator=g)
        times = {"kdtree": [], "matmul": []}
        rounds = max(5, min(repeats, int(repeats * 2e6 / (n * m))))  # fewer rounds of the big ones
        for _ in range(3):  # warm-up, then rounds of both so that drift hits both alike
            for search in times:
                chamfer_distance(x, y, search=search).distance.backward()
        for _ in range(rounds):
            for search in times:
                times[search] += _time(lambda: chamfer_distance(x, y, search=search).distance.backward(), 1)
        med = {k: statistics.median(v) for k, v in times.items()}
        rows.append({"n": n, "m": m, "kdtree_ms": 1e3 * med["kdtree"], "matmul_ms": 1e3 * med["matmul"],
                     "speedup": med["matmul"] / med["kdtree"], "repeats": rounds})
        print(rows[-1], flush=True)
    return rows


def refine_timings(samples: int) -> dict:
    from sft.classical.matching import texture_matches
    from sft.eval.protocols import get_protocol, protocol_data
    from sft.learned.predict import predict
    from sft.refine import RefineSettings, refine

    from sft.data import load_split

    split = load_split(protocol_data(get_protocol("paper"), limit=samples), allow_incomplete=True)
    template = split.template
    per = {"kdtree": [], "matmul": []}
    diffs = []
    shipped = chamfer_module._KDTREE_MIN_POINTS
    for i in range(samples):
        obs = split.observation(i)
        init, matches = predict(obs, template), texture_matches(obs, template)
        out = {}
        for search in per:
            # 'auto' is the shipped choice; the dense one is forced through the size threshold
            chamfer_module._KDTREE_MIN_POINTS = shipped if search == "kdtree" else 10**12
            t0 = time.perf_counter()
            out[search] = refine(obs, template, init, RefineSettings(iterations=200, weights="wide", flow_every=40, wide_until=0.6), matches=matches).vertices
            per[search].append(time.perf_counter() - t0)
        diffs.append(float((out["kdtree"] - out["matmul"]).norm(dim=-1).max()))
        print(i, {k: round(v[-1], 2) for k, v in per.items()}, f"max vertex difference {diffs[-1]:.2g}", flush=True)
    chamfer_module._KDTREE_MIN_POINTS = shipped
    med = {k: statistics.median(v) for k, v in per.items()}
    return {"samples": samples, "kdtree_s": med["kdtree"], "matmul_s": med["matmul"],
            "speedup": med["matmul"] / med["kdtree"], "per_sample_s": per, "max_vertex_difference": diffs}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--samples", type=int, default=4, help="paper test samples refined with each search (0: none)")
    p.add_argument("--repeats", type=int, default=50)
    p.add_argument("--json", default=None)
    args = p.parse_args()
    torch.set_num_threads(1)
    report = {
        "command": "OMP_NUM_THREADS=1 python benchmarks/chamfer_search.py " + " ".join(
            f"--{k} {v}" for k, v in vars(args).items() if v is not None),
        "threads": torch.get_num_threads(), "machine": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(), "versions": library_versions(),
        "search": search_timings([(1500, 1200), (5000, 5000), (20000, 20000)], args.repeats),
    }
    if args.samples:
        report["refine"] = refine_timings(args.samples)
        print({k: v for k, v in report["refine"].items() if k != "per_sample_s"})
    if args.json:
        atomic_write_json(args.json, report)


if __name__ == "__main__":
    main()
