"""Speed and fidelity of the differentiable splat renderer (issue: refinement, part 1).

Targets: forward+backward at 128 x 128 for the 21 x 31 template within 20 ms on one core, reported
as a ratio to the exact renderer's forward time on the same mesh in the same run; depth error
against the exact renderer under 0.5 % of the depth range on the `paper` test samples.

    OMP_NUM_THREADS=1 python benchmarks/splat_renderer.py --samples 50
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import torch

from sft.eval.protocols import get_protocol, protocol_data
from sft.versions import library_versions
from sft.io import atomic_write_json
from sft.render import render_template
from sft.render.splat import SplatSettings, splat


def _median_iqr(times: list[float]) -> dict:
    q = np.percentile(times, [25, 50, 75])
    return {"median_ms": float(1e3 * q[1]), "iqr_ms": float(1e3 * (q[2] - q[0])), "runs": len(times)}


def _timings(split, settings: SplatSettings, repeats: int) -> dict:
    """Medians over repeated runs on sample 0, the exact renderer timed in the same loop."""
    template, texture = split.template, split.template.texture_tensor()
    obs, verts = split.observation(0), split.verts(0)
    kwargs = {"uvs": template.uvs, "texture": texture, "settings": settings}
    for _ in range(3):  # warm-up
        render_template(template, obs.camera, verts)
        splat(verts[None], template.faces, obs.camera, **kwargs)
    exact_t, fwd_t, fb_t = [], [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        render_template(template, obs.camera, verts)
        exact_t.append(time.perf_counter() - t0)
        v = verts[None].clone().requires_grad_()
        t0 = time.perf_counter()
        with torch.no_grad():
            splat(v, template.faces, obs.camera, **kwargs)
        fwd_t.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        out = splat(v, template.faces, obs.camera, **kwargs)
        (out.rgb.sum() + out.depth.sum() + out.normals.sum() + out.silhouette.sum()).backward()
        fb_t.append(time.perf_counter() - t0)
    exact_ms, fb_ms = _median_iqr(exact_t), _median_iqr(fb_t)
    return {
        "exact_forward": exact_ms, "splat_forward": _median_iqr(fwd_t), "splat_forward_backward": fb_ms,
        "ratio_forward_backward_to_exact_forward": fb_ms["median_ms"] / exact_ms["median_ms"],
        "target_forward_backward_ms<=20": fb_ms["median_ms"] <= 20.0,
    }


def _fidelity(split, settings: SplatSettings, samples: int) -> dict:
    """Splat versus exact renders of the first ``samples`` ground-truth meshes."""
    template, texture = split.template, split.template.texture_tensor()
    depth_rel, depth_mean, angle, iou = [], [], [], []
    for i in range(samples):
        obs, verts = split.observation(i), split.verts(i)
        exact = render_template(template, obs.camera, verts)
        with torch.no_grad():
            soft = splat(verts[None], template.faces, obs.camera, uvs=template.uvs, texture=texture,
                         settings=settings)
        m, sil = exact.mask[0, 0], soft.silhouette[0, 0] > 0.5
        both = m & sil
        span = float(exact.depth[exact.mask].max() - exact.depth[exact.mask].min())
        err = (soft.depth[0, 0] - exact.depth[0, 0]).abs()[both]
        depth_mean.append(float(err.mean()))
        depth_rel.append(float(err.mean()) / span)
        cos = (soft.normals[0] * exact.normals[0]).sum(0)[both].clamp(-1, 1)
        angle.append(float(torch.rad2deg(torch.acos(cos)).mean()))
        iou.append(float((m & sil).sum() / (m | sil).sum()))
    return {
        "samples": samples,
        "depth_mae_mean": statistics.mean(depth_mean),
        "depth_mae_over_range_mean": statistics.mean(depth_rel),
        "depth_mae_over_range_max": max(depth_rel),
        "normal_angle_deg_mean": statistics.mean(angle),
        "mask_iou_mean": statistics.mean(iou), "mask_iou_min": min(iou),
        "target_depth_error<0.5%_of_range": bool(max(depth_rel) < 0.005),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--samples", type=int, default=50, help="paper test samples for the fidelity figures")
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--subdivisions", default="2,3",
                        help="samples-per-face settings to compare (n: n^2 per face); the default setting is marked")
    parser.add_argument("--data", default=None, help="root of the protocol data (default $SFT_DATA or ~/.cache/sft)")
    parser.add_argument("--json", type=Path, default=Path(__file__).parent / "results" / "splat_renderer.json")
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)

    split_dir = protocol_data(get_protocol("paper"), args.data, limit=args.samples, progress=False)
    from sft.data import load_split

    split = load_split(split_dir, allow_incomplete=True)
    obs = split.observation(0)
    runs = []
    for n in (int(x) for x in args.subdivisions.split(",")):
        settings = replace(SplatSettings(), subdivision=n)
        runs.append({
            "settings": settings.__dict__,
            "is_default": settings == SplatSettings(),
            "timing": _timings(split, settings, args.repeats),
            "fidelity": _fidelity(split, settings, args.samples),
        })
        print(json.dumps(runs[-1], indent=1))
    report = {
        "command": (f"OMP_NUM_THREADS=1 python benchmarks/splat_renderer.py --samples {args.samples} "
                    f"--repeats {args.repeats} --subdivisions {args.subdivisions}"),
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "torch_threads": torch.get_num_threads()},
        "versions": library_versions(),
        "image_size": [obs.height, obs.width], "faces": split.template.num_faces,
        "runs": runs,
    }
    atomic_write_json(args.json, report)


if __name__ == "__main__":
    main()
