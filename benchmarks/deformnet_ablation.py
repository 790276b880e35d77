"""DeformNet ablation (report section 4.3, figure 7): what each loss term, the UV Fourier features and
the RGB input contribute.

Trains five variants from scratch with the same data, seed and budget, then scores each network alone
(no refinement) on the first `paper` test samples:

1. ``displacement``: displacement loss only, raw UVs (no Fourier features);
2. ``+normal+curvature``: adds the face-normal and Rayleigh-quotient curvature losses;
3. ``+fourier``: adds the UV Fourier features (the report's full model; no isometry term);
4. ``+isometry``: adds the isometry regulariser at weight 1 (the loss of the first shipped model);
5. ``rgb-free``: variant 3 without the RGB encoder (the report's future work).

The report plots image depth and image normal losses; here the same images are compared (depth MAE
and the normal angle inside the observed mask, the estimate rendered exactly with the observation's
camera) next to the vertex errors. Re-running the command resumes: finished variants are not
retrained (``train_deformnet`` resumes from each variant's ``last.pt``).

    OMP_NUM_THREADS=2 python benchmarks/deformnet_ablation.py --data /tmp/sft-train/train \\
        --out /tmp/ablation --epochs 6 --threads 2 --test-limit 200
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shutil
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "2")

import numpy as np
import torch

from sft.eval.metrics import evaluate
from sft.eval.protocols import get_protocol, protocol_data
from sft.versions import library_versions
from sft.eval.figures import save_figure
from sft.io import atomic_write_json
from sft.learned.checkpoint import load_checkpoint
from sft.learned.losses import DISPLACEMENT_ONLY, ISOMETRY_1, DeformLossWeights
from sft.learned.predict import predict
from sft.training.train import TrainConfig, train_deformnet

ALL = ("rgb", "depth", "normals")
NO_ISOMETRY = DeformLossWeights(1.0, 0.3, 1000.0, 0.0)

# name -> (loss weights, Fourier features, modalities)
VARIANTS = {
    "displacement": (DISPLACEMENT_ONLY, False, ALL),
    "+normal+curvature": (NO_ISOMETRY, False, ALL),
    "+fourier": (NO_ISOMETRY, True, ALL),
    "+isometry": (ISOMETRY_1, True, ALL),
    "rgb-free": (NO_ISOMETRY, True, ("depth", "normals")),
}
METRICS = ("mean_vertex_error", "occluded_vertex_error", "normal_angle_deg", "depth_mae", "image_normal_deg")


def image_normal_angle(verts: torch.Tensor, template, obs) -> float:
    """Mean angle (degrees) between the estimate's exactly rendered normals and the observation's,
    over pixels inside both masks."""
    from sft.render.raycast import render_template

    r = render_template(template, obs.camera, verts.detach().float().cpu())
    both = obs.mask[0].cpu() & r.mask[0, 0]
    if not both.any():
        return math.nan
    cos = (r.normals[0] * obs.normals.cpu()).sum(0).clamp(-1, 1)
    return float(torch.rad2deg(torch.acos(cos[both])).mean())


def score(checkpoint: Path, split, limit: int) -> dict:
    """Per-metric mean and std of the network alone over the first ``limit`` samples of ``split``."""
    rows = []
    for i in range(limit):
        obs, truth = split.observation(i), split.verts(i)
        verts = predict(obs, split.template, checkpoint=checkpoint)
        m = evaluate(verts, truth, split.template, obs=obs, hausdorff=False)
        m["image_normal_deg"] = image_normal_angle(verts, split.template, obs)
        rows.append(m)
    out = {}
    for key in METRICS:
        v = np.array([r[key] for r in rows], dtype=float)
        v = v[np.isfinite(v)]  # occluded error is undefined where every vertex is seen
        out[key] = ({"mean": float(v.mean()), "std": float(v.std()), "median": float(np.median(v)), "n": int(v.size)}
                    if v.size else {"mean": math.nan, "std": math.nan, "median": math.nan, "n": 0})
    return out


def figure(report: dict, path: Path) -> None:
    """Validation curves per variant and bars of the test metrics (the report's figure 7 compares
    image depth and image normal losses per variant)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(report["variants"])
    colours = [f"C{i}" for i in range(len(names))]  # one colour per variant in every panel
    fig, axes = plt.subplots(1, 4, figsize=(17, 3.8))
    for name, colour in zip(names, colours):
        h = report["variants"][name]["history"]
        axes[0].plot([r["epoch"] for r in h], [r["val_vertex_error"] for r in h], marker="o", label=name, color=colour)
    axes[0].set_xlabel("epoch")
    axes[0].set_ylabel("validation mean vertex error")
    axes[0].set_title("Validation during training")
    axes[0].legend(fontsize=8)
    for ax, key, label in zip(axes[1:], ("mean_vertex_error", "depth_mae", "image_normal_deg"),
                              ("mean vertex error", "image depth MAE", "image normal angle (deg)")):
        means = [report["variants"][n]["test"][key]["mean"] for n in names]
        ax.bar(range(len(names)), means, color=colours)
        ax.set_xticks(range(len(names)), names, rotation=25, ha="right", fontsize=8)
        ax.set_title(f"Test: {label}")
    fig.suptitle(f"DeformNet ablation: {report['epochs']} epochs on {report['train_samples']} pairs, "
                 f"network alone on the first {report['test_samples']} paper test samples", fontsize=10)
    save_figure(fig, path)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, required=True, help="training split made by `sft generate`")
    parser.add_argument("--out", type=Path, required=True, help="one training folder per variant")
    parser.add_argument("--epochs", type=int, default=6)
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--max-samples", type=int, default=None)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--test-limit", type=int, default=200)
    parser.add_argument("--test-data", default=None, help="root of the paper protocol's data (made if missing)")
    parser.add_argument("--variants", default=",".join(VARIANTS))
    parser.add_argument("--json", type=Path, default=Path(__file__).parent / "results" / "deformnet_ablation.json")
    parser.add_argument("--figure", type=Path, default=Path(__file__).parents[1] / "docs" / "results" / "ablation.png")
    parser.add_argument("--replot", action="store_true", help="only redraw the figure from --json")
    args = parser.parse_args()
    if args.replot:
        figure(json.loads(args.json.read_text()), args.figure)
        return
    names = [n.strip() for n in args.variants.split(",") if n.strip()]
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        raise SystemExit(f"unknown variants {unknown}; choose from {list(VARIANTS)}")
    torch.set_num_threads(args.threads)
    from sft.data import load_split

    test = load_split(protocol_data(get_protocol("paper"), args.test_data, limit=args.test_limit), allow_incomplete=True)
    report = {"command": "OMP_NUM_THREADS={} python benchmarks/deformnet_ablation.py --data {} --out {} --epochs {} "
                         "--threads {} --test-limit {}".format(os.environ["OMP_NUM_THREADS"], args.data, args.out,
                                                               args.epochs, args.threads, args.test_limit),
              "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "torch_threads": args.threads},
              "versions": library_versions(), "epochs": args.epochs, "batch_size": args.batch_size,
              "test_samples": args.test_limit, "variants": {}}
    first = None
    for name in names:
        weights, fourier, modalities = VARIANTS[name]
        run = args.out / name.replace("+", "plus-")
        run.mkdir(parents=True, exist_ok=True)
        if first is not None and (first / "placements.pt").exists() and not (run / "placements.pt").exists():
            shutil.copy2(first / "placements.pt", run / "placements.pt")  # same split: placements are shared
        t0 = time.perf_counter()
        config = TrainConfig(epochs=args.epochs, batch_size=args.batch_size, weights=weights, use_fourier=fourier,
                             modalities=modalities, max_samples=args.max_samples, seed=0)
        result = train_deformnet(args.data, run, config)
        first = first or run
        history = result["history"]
        report["train_samples"] = int(load_checkpoint(run / "best.pt")["config"]["extra"]["train_samples"])
        report["variants"][name] = {
            "loss_weights": weights.__dict__, "fourier": fourier, "modalities": list(modalities),
            "train_seconds": float(sum(h["seconds"] for h in history)), "history": history,
            "best_val_vertex_error": result["best_val_vertex_error"],
            "test": score(run / "best.pt", test, args.test_limit),
        }
        print(f"{name}: val {result['best_val_vertex_error']:.4f}, test "
              f"{report['variants'][name]['test']['mean_vertex_error']['mean']:.4f} ({time.perf_counter() - t0:.0f} s)")
        atomic_write_json(args.json, report)  # partial results survive a crash
    figure(report, args.figure)
    print(f"wrote {args.json} and {args.figure}")


if __name__ == "__main__":
    main()
