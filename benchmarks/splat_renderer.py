"""Speed and fidelity of the differentiable splat renderer (issue: refinement, part 1).

Targets: forward+backward at 128 x 128 for the 21 x 31 template within 20 ms on one core, reported
as a ratio to the exact renderer's forward time on the same mesh in the same run; depth error
against the exact renderer under 0.5 % of the depth range on the `paper` test samples.

    OMP_NUM_THREADS=1 python benchmarks/splat_renderer.py --samples 50
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from sft.eval.protocols import get_protocol, protocol_data  # noqa: E402
from sft.fitting import library_versions  # noqa: E402
from sft.io import atomic_write_json  # noqa: E402
from sft.render import render_template  # noqa: E402
from sft.render.splat import SplatSettings, splat  # noqa: E402


def _median_iqr(times: list[float]) -> dict:
    q = np.percentile(times, [25, 50, 75])
    return {"median_ms": float(1e3 * q[1]), "iqr_ms": float(1e3 * (q[2] - q[0])), "runs": len(times)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--samples", type=int, default=50, help="paper test samples for the fidelity figures")
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--data", default=None, help="root of the protocol data (default $SFT_DATA or ~/.cache/sft)")
    parser.add_argument("--json", type=Path, default=Path(__file__).parent / "results" / "splat_renderer.json")
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)

    split_dir = protocol_data(get_protocol("paper"), args.data, limit=args.samples, progress=False)
    from sft.data import load_split

    split = load_split(split_dir, allow_incomplete=True)
    template = split.template
    texture = template.texture_tensor()
    settings = SplatSettings()

    # Timing on sample 0: warm-up, then medians of repeated runs, both renderers in this run.
    obs = split.observation(0)
    verts = split.verts(0)
    for _ in range(3):
        render_template(template, obs.camera, verts)
        splat(verts[None], template.faces, obs.camera, uvs=template.uvs, texture=texture)
    exact_t, fwd_t, fb_t = [], [], []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        render_template(template, obs.camera, verts)
        exact_t.append(time.perf_counter() - t0)
        v = verts[None].clone().requires_grad_()
        t0 = time.perf_counter()
        with torch.no_grad():
            splat(v, template.faces, obs.camera, uvs=template.uvs, texture=texture)
        fwd_t.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        out = splat(v, template.faces, obs.camera, uvs=template.uvs, texture=texture)
        (out.rgb.sum() + out.depth.sum() + out.normals.sum() + out.silhouette.sum()).backward()
        fb_t.append(time.perf_counter() - t0)

    # Fidelity on the first N samples.
    depth_rel, depth_mean, angle, iou = [], [], [], []
    for i in range(args.samples):
        obs, verts = split.observation(i), split.verts(i)
        exact = render_template(template, obs.camera, verts)
        with torch.no_grad():
            soft = splat(verts[None], template.faces, obs.camera, uvs=template.uvs, texture=texture)
        m, sil = exact.mask[0, 0], soft.silhouette[0, 0] > 0.5
        both = m & sil
        span = float(exact.depth[exact.mask].max() - exact.depth[exact.mask].min())
        err = (soft.depth[0, 0] - exact.depth[0, 0]).abs()[both]
        depth_mean.append(float(err.mean()))
        depth_rel.append(float(err.mean()) / span)
        cos = (soft.normals[0] * exact.normals[0]).sum(0)[both].clamp(-1, 1)
        angle.append(float(torch.rad2deg(torch.acos(cos)).mean()))
        iou.append(float((m & sil).sum() / (m | sil).sum()))

    exact_ms = _median_iqr(exact_t)
    fb_ms = _median_iqr(fb_t)
    report = {
        "command": f"OMP_NUM_THREADS=1 python benchmarks/splat_renderer.py --samples {args.samples} --repeats {args.repeats}",
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "torch_threads": torch.get_num_threads()},
        "versions": library_versions(),
        "settings": settings.__dict__,
        "image_size": [obs.height, obs.width], "faces": template.num_faces,
        "timing": {
            "exact_forward": exact_ms, "splat_forward": _median_iqr(fwd_t), "splat_forward_backward": fb_ms,
            "ratio_forward_backward_to_exact_forward": fb_ms["median_ms"] / exact_ms["median_ms"],
            "target_forward_backward_ms<=20": fb_ms["median_ms"] <= 20.0,
        },
        "fidelity": {
            "samples": args.samples,
            "depth_mae_mean": statistics.mean(depth_mean),
            "depth_mae_over_range_mean": statistics.mean(depth_rel),
            "depth_mae_over_range_max": max(depth_rel),
            "normal_angle_deg_mean": statistics.mean(angle),
            "mask_iou_mean": statistics.mean(iou), "mask_iou_min": min(iou),
            "target_depth_error<0.5%_of_range": bool(max(depth_rel) < 0.005),
        },
    }
    atomic_write_json(args.json, report)
    print(report["timing"], report["fidelity"], sep="\n")


if __name__ == "__main__":
    main()
