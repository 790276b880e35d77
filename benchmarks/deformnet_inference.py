"""DeformNet inference time per observation (target: under 20 ms), one thread, batch 1.

Times the network alone and the whole ``deformnet`` method (the flat placement it starts from, plus
the network) on `paper` test samples, medians over repeated runs.

    OMP_NUM_THREADS=1 python benchmarks/deformnet_inference.py --checkpoint sft/learned/weights/deformnet.pt
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import torch

from sft.eval.protocols import get_protocol, protocol_data
from sft.versions import library_versions
from sft.io import atomic_write_json
from sft.learned.checkpoint import load_model
from sft.learned.predict import DEFAULT_CHECKPOINT, predict


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", type=Path, default=DEFAULT_CHECKPOINT)
    parser.add_argument("--samples", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--data", default=None)
    parser.add_argument("--json", type=Path, default=Path(__file__).parent / "results" / "deformnet_inference.json")
    args = parser.parse_args()
    torch.set_num_threads(1)
    from sft.data import load_split

    split = load_split(protocol_data(get_protocol("paper"), args.data, limit=args.samples, progress=False), allow_incomplete=True)
    template = split.template
    model = load_model(args.checkpoint, template)
    net_t, method_t = [], []
    for i in range(args.samples):
        obs = split.observation(i)
        x = (obs.rgb[None], obs.depth[None], obs.normals[None])
        with torch.no_grad():
            model(*x)  # warm-up
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                model(*x)
                net_t.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        predict(obs, template, checkpoint=args.checkpoint)
        method_t.append(time.perf_counter() - t0)
    report = {
        "command": f"OMP_NUM_THREADS=1 python benchmarks/deformnet_inference.py --checkpoint {args.checkpoint}",
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "torch_threads": torch.get_num_threads()},
        "versions": library_versions(), "encoder": model.config.encoder, "image_size": list(model.config.image_size),
        "network_ms_median": 1e3 * float(np.median(net_t)), "network_ms_p90": 1e3 * float(np.percentile(net_t, 90)),
        "method_ms_median": 1e3 * float(np.median(method_t)),
        "target_network_under_20ms": bool(np.median(net_t) < 0.020),
    }
    atomic_write_json(args.json, report)
    print(report)


if __name__ == "__main__":
    main()
