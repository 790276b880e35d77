"""Benchmark figures (matplotlib, PNG, written atomically).

(a) mean vertex error per method with std bars (the report's figure 5); (b) renders of a few
samples, ground truth and each method: RGB, colourised depth, normals (figure 6); (c) the error
distribution per method; (d) error against the occluded fraction of the cloth.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from sft.plotting import new_figure, save_png

__all__ = ["write_figures", "save_figure"]


def save_figure(fig, path: Path) -> None:
    """Save a figure from :func:`sft.plotting.new_figure` as PNG, atomically."""
    save_png(fig, path, dpi=90, bbox_inches="tight")


def write_figures(out: Path, split, records: list[dict], methods: list[str], *, samples: list[int]) -> dict[str, str]:
    """Write the four figures into ``out``; returns ``{title: file name}``."""
    ok = {m: [r for r in records if r["method"] == m and r.get("success")] for m in methods}
    errors = {m: np.array([r["mean_vertex_error"] for r in ok[m]]) for m in methods}
    figures = {}

    # (a) mean and std
    fig, ax = new_figure(figsize=(1.2 + 1.1 * len(methods), 3.6))
    means = [errors[m].mean() if errors[m].size else np.nan for m in methods]
    stds = [errors[m].std() if errors[m].size else 0.0 for m in methods]
    ax.bar(methods, means, yerr=stds, capsize=4, color="#4c78a8")
    ax.set_ylabel("mean vertex error (template units)")
    ax.set_title("Mean vertex error (std bars)")
    ax.tick_params(axis="x", rotation=20)
    save_figure(fig, out / "fig_mean_error.png")
    figures["Mean vertex error per method"] = "fig_mean_error.png"

    # (c) distribution
    fig, ax = new_figure(figsize=(5.5, 3.6))
    for m in methods:
        if errors[m].size:
            e = np.sort(errors[m])
            ax.plot(e, np.arange(1, e.size + 1) / e.size, label=m)
    ax.set_xlabel("mean vertex error")
    ax.set_ylabel("fraction of samples")
    ax.set_title("Error distribution (CDF)")
    ax.legend()
    save_figure(fig, out / "fig_error_cdf.png")
    figures["Error distribution"] = "fig_error_cdf.png"

    # (d) error against occlusion
    fig, ax = new_figure(figsize=(5.5, 3.6))
    for m in methods:
        occ = np.array([r.get("occluded_fraction", np.nan) for r in ok[m]], dtype=float)
        if occ.size:
            ax.scatter(occ, errors[m], s=8, alpha=0.6, label=m)
    ax.set_xlabel("occluded fraction of the vertices")
    ax.set_ylabel("mean vertex error")
    ax.set_title("Error against occlusion")
    ax.legend()
    save_figure(fig, out / "fig_error_vs_occlusion.png")
    figures["Error against occlusion"] = "fig_error_vs_occlusion.png"

    # (b) renders
    from sft.render.raycast import render_template

    rows = ["truth"] + methods
    if samples:
        # One row per mesh (truth, then each method); per sample three columns: RGB, depth, normals.
        fig, axes = new_figure(len(rows), len(samples) * 3, figsize=(1.5 * 3 * len(samples), 1.5 * len(rows)), squeeze=False)
        for s_i, index in enumerate(samples):
            obs = split.observation(index)
            for r_i, name in enumerate(rows):
                if name == "truth":
                    verts = split.verts(index)
                else:
                    path = out / "estimates" / name / f"{index:05d}.npy"
                    verts = torch.from_numpy(np.load(path)) if path.is_file() else None
                cells = axes[r_i, 3 * s_i:3 * s_i + 3]
                if verts is None:
                    cells[1].text(0.5, 0.5, "failed", ha="center", va="center", transform=cells[1].transAxes)
                else:
                    r = render_template(split.template_at(index), obs.camera, verts)
                    d = r.depth[0, 0].numpy()
                    n = r.normals[0].permute(1, 2, 0).numpy()
                    cells[0].imshow(r.rgb[0].permute(1, 2, 0).numpy())
                    cells[1].imshow(np.ma.masked_where(d <= 0, d), cmap="viridis")
                    cells[2].imshow(np.where(np.abs(n).sum(-1, keepdims=True) > 0, (n + 1) / 2, 1.0))
                if r_i == 0:
                    for ax, label in zip(cells, ("RGB", "depth", "normals")):
                        ax.set_title(f"#{index} {label}", fontsize=8)
                if s_i == 0:
                    cells[0].set_ylabel(name, fontsize=8)
        for ax in axes.ravel():
            ax.set_xticks([])
            ax.set_yticks([])
        save_figure(fig, out / "fig_renders.png")
        figures["Renders of ground truth and estimates"] = "fig_renders.png"
    return figures
