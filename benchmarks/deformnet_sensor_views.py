"""DeformNet alone on exact and on camera-prepared views: a candidate checkpoint against the shipped one.

The effect of training on a mix of exact and sensor views (``sft train --data S/train --sensor-data
S/train``), measured on the network's own output (before any refinement), for both weights in the
same run:

- ``held_out``: the last ``--held-out`` samples of a split made with ``sft generate --sensor`` (those
  ``sft train`` holds out, 5% of the first ``--max-samples``), each in its exact view and in its
  sensor view (prepared as ``sft fit`` prepares a camera's files);
- ``paper-<condition>``: the first ``--samples`` `paper` test samples, their exact observation and
  their frames through the simulated sensor at 256 x 256 as ``benchmarks/rgbd_robustness.py`` makes
  them (``clean``, ``noise``, ...), prepared the same way.

Mean vertex error in template units in each observation's own world frame. Errors of `hybrid` (the
refinement after the network) are ``rgbd_robustness.py --set network.checkpoint=...``'s.

    OMP_NUM_THREADS=1 python benchmarks/deformnet_sensor_views.py --checkpoint runs/sensor-mix/best.pt \\
        --split /tmp/sensor-data/train --max-samples 1420 --samples 20 --json /tmp/views.json
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import sys
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))


def _errors(pairs, checkpoints: dict, template) -> dict:
    from sft.learned.predict import predict

    out = {name: [] for name in checkpoints}
    for obs, truth in pairs:
        for name, ck in checkpoints.items():
            out[name].append(float((predict(obs, template, checkpoint=ck) - truth).norm(dim=-1).mean()))
    return out


def _held_out(split_dir: str, max_samples: int | None, count: int):
    from sft.data import load_split

    split = load_split(split_dir, allow_incomplete=True)
    done = np.asarray(split.field("done")) != 0
    n = int(max_samples or len(done))
    held = range(max(0, n - max(1, math.ceil(0.05 * n)) if count is None else n - count), n)
    sensor = split.sensor_split()
    ok = np.asarray(sensor.field("done"))
    exact = [(split.observation(i), split.verts(i)) for i in held if done[i] and ok[i]]
    seen = [(sensor.observation(i), sensor.verts(i)) for i in held if done[i] and ok[i]]
    return split.template, {"exact": exact, "sensor": seen}


def _paper_frames(data: str | None, samples: int, conditions: list[str]):
    import rgbd_robustness as rr

    from sft.data import load_split
    from sft.eval.protocols import get_protocol, protocol_data
    from sft.rgbd.prepare import prepare_rgbd

    split = load_split(protocol_data(get_protocol("paper"), data, limit=samples, progress=False), allow_incomplete=True)
    sets = {}
    for cond in conditions:
        pairs = []
        for i in range(samples):
            if cond == "exact":
                pairs.append((split.observation(i), split.verts(i)))
                continue
            frame, truth_cam = rr.make_frame(split, i, cond)
            obs = prepare_rgbd(frame, split.template, metres_per_unit=rr.MPU).observation
            w2c = obs.camera.world_to_camera[0].double()
            pairs.append((obs, ((torch.from_numpy(truth_cam) / rr.MPU - w2c[:3, 3]) @ w2c[:3, :3]).float()))
        sets[cond] = pairs
    return split.template, sets


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", required=True, help="the candidate weights")
    parser.add_argument("--split", required=True, help="a split made with `sft generate --sensor` (its held-out end)")
    parser.add_argument("--max-samples", type=int, default=None, help="as given to `sft train`")
    parser.add_argument("--held-out", type=int, default=None, help="samples at the end (default: the 5% sft train holds out)")
    parser.add_argument("--samples", type=int, default=20, help="first `paper` test samples")
    parser.add_argument("--conditions", default="exact,clean,noise,missing")
    parser.add_argument("--data", default=None, help="root of the paper protocol's data (made if missing)")
    parser.add_argument("--json", type=Path, default=Path(__file__).parent / "results" / "deformnet_sensor_views.json")
    args = parser.parse_args()
    torch.set_num_threads(1)
    from tqdm import tqdm

    from sft.io import atomic_write_json
    from sft.versions import library_versions

    checkpoints = {"shipped": None, "candidate": args.checkpoint}
    template, held = _held_out(args.split, args.max_samples, args.held_out)
    groups = {f"held_out-{k}": (template, v) for k, v in held.items()}
    paper_template, frames = _paper_frames(args.data, args.samples, args.conditions.split(","))
    groups.update({f"paper-{k}": (paper_template, v) for k, v in frames.items()})
    report = {"command": "OMP_NUM_THREADS=1 python " + " ".join(sys.argv),
              "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "torch_threads": 1},
              "versions": library_versions(), "checkpoints": {"shipped": "sft/learned/weights/deformnet.pt",
                                                               "candidate": str(args.checkpoint)}, "groups": {}}
    for name, (tmpl, pairs) in tqdm(groups.items(), desc="views"):
        errs = _errors(pairs, checkpoints, tmpl)
        a, b = np.array(errs["shipped"]), np.array(errs["candidate"])
        report["groups"][name] = {"samples": len(a), "shipped_mean": float(a.mean()), "candidate_mean": float(b.mean()),
                                  "shipped_median": float(np.median(a)), "candidate_median": float(np.median(b)),
                                  "ratio": float(b.mean() / a.mean()), "candidate_better": int((b < a).sum())}
        print(f"{name:18s} n={len(a):3d} shipped {a.mean():.4f} candidate {b.mean():.4f} ({b.mean() / a.mean():.2f}x), "
              f"better on {int((b < a).sum())}", flush=True)
    atomic_write_json(args.json, report)


if __name__ == "__main__":
    main()
