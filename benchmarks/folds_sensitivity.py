"""How far a `folds` state moves when its grasps change a little: is simulating candidate grasps a
way to find starts for `hybrid`?

Each listed `folds` test sample is simulated again from its own seed (it must come out equal to
the stored vertices), then with one range of the preset widened by ``--change`` (2% by default: the
lift, the gripper speed or the planar distance of every Bezier move; every other draw the same),
and the mean vertex distance to the stored state is written. Large distances for 2% changes say
that the settled state is chaotic in the grasp: a search over simulated grasps would need the
grasps nearly exactly.

    OMP_NUM_THREADS=1 SFT_DATA=/tmp/sft-data python benchmarks/folds_sensitivity.py --samples 2,18,34,44 \\
        --json benchmarks/results/folds_sensitivity.json
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np


def changed_presets(change: float) -> dict:
    from sft.sim.presets import get_preset

    base = get_preset("folds")
    f = 1.0 + change
    return {
        "same": base,
        f"lift x{f:g}": dataclasses.replace(base, lift=(base.lift[0] * f, base.lift[1] * f)),
        f"speed x{f:g}": dataclasses.replace(base, speed=base.speed * f),
        f"distance x{f:g}": dataclasses.replace(base, distance=(base.distance[0] * f, base.distance[1] * f)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--samples", default="2,18,34,44", help="comma-separated `folds` test indices")
    parser.add_argument("--change", type=float, default=0.02, help="relative widening of one range")
    parser.add_argument("--data", default=None, help="where the protocol's data are kept (made if missing)")
    parser.add_argument("--json", type=Path, required=True)
    args = parser.parse_args()

    from sft.data import load_split
    from sft.data.generate import SPLITS, sample_seed_sequences
    from sft.eval.protocols import get_protocol, protocol_data
    from sft.versions import library_versions
    from sft.io import atomic_write_json
    from sft.sim import ClothScene, simulate_sample

    indices = [int(x) for x in args.samples.split(",")]
    protocol = get_protocol("folds")
    split = load_split(protocol_data(protocol, args.data, limit=max(indices) + 1, progress=False), allow_incomplete=True)
    seed = int(split.meta["seed"])
    scene = ClothScene(split.template)
    rows = []
    for i in indices:
        truth = split.verts(i).numpy()
        row = {"index": i}
        for name, preset in changed_presets(args.change).items():
            sim_seq, _ = sample_seed_sequences(seed, SPLITS["test"], i)
            t0 = time.process_time()
            result = simulate_sample(split.template, np.random.default_rng(sim_seq), preset=preset, scene=scene)
            row[name] = {"mean_vertex_distance": float(np.linalg.norm(result.verts - truth, axis=1).mean()),
                         "grasps": len(result.grasps), "cpu_seconds": time.process_time() - t0}
        if row["same"]["mean_vertex_distance"] > 1e-6:
            raise SystemExit(f"sample {i} did not come out the same from its seed: the data were made by other code")
        rows.append(row)
        print(row, flush=True)
    changed = [v["mean_vertex_distance"] for r in rows for k, v in r.items() if k not in ("index", "same")]
    report = {
        "command": f"OMP_NUM_THREADS=1 python benchmarks/folds_sensitivity.py --samples {args.samples} "
                   f"--change {args.change} --json {args.json}",
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
        "versions": library_versions(), "change": args.change, "rows": rows,
        "summary": {"changed_runs": len(changed), "mean_vertex_distance_median": float(np.median(changed)),
                    "min": float(np.min(changed)), "max": float(np.max(changed))},
    }
    atomic_write_json(args.json, report)
    print(report["summary"])


if __name__ == "__main__":
    main()
