"""Fit an observation folder and write the results (what `sft fit` does).

Outputs in ``out``: ``mesh.obj`` (+ material and texture), ``result.json`` (method, options,
success, timings, versions, and the vertex error when the folder holds ``gt_mesh.obj``) and
``comparison.png`` (observed against rendered RGB, depth and normals).
"""

from __future__ import annotations

import os
import platform
from pathlib import Path

import numpy as np
import torch

from sft.errors import InputError
from sft.estimate import fit
from sft.io import atomic_write_json
from sft.observation import Observation
from sft.template import Template

__all__ = ["fit_folder", "library_versions", "comparison_figure", "loss_curve"]

RESULT_FILES = ("mesh.obj", "result.json", "comparison.png")


def library_versions() -> dict[str, str]:
    import kornia

    from sft import __version__
    from sft._open3d import o3d

    return {
        "sft": __version__, "python": platform.python_version(), "torch": torch.__version__,
        "kornia": kornia.__version__, "open3d": o3d.__version__, "numpy": np.__version__,
    }


def fit_folder(
    folder: str | os.PathLike,
    out: str | os.PathLike,
    *,
    template: str | os.PathLike | Template | None = None,
    method: str = "hybrid",
    overwrite: bool = False,
    **options,
) -> str:
    """Load ``folder``, fit it with ``method`` and write the results to ``out``; returns a summary line."""
    out = Path(out)
    if not overwrite and any((out / name).exists() for name in RESULT_FILES):
        raise InputError(f"{out}: already holds fit results; pass --overwrite to replace them")
    obs = Observation.load(folder)
    if template is None:
        tmpl = Template.grid()
    elif isinstance(template, Template):
        tmpl = template
    else:
        tmpl = Template.load(template)
    result = fit(obs, tmpl, method=method, **options)

    out.mkdir(parents=True, exist_ok=True)
    tmpl.save(out / "mesh.obj", verts=result.vertices.detach().cpu())
    record = {
        "method": method,
        "options": {k: repr(v) for k, v in options.items()},
        "success": result.success,
        "message": result.message,
        "info": result.info,
        "observation": str(Path(folder).resolve()),
        "template": tmpl.name,
        "num_verts": tmpl.num_verts,
        "versions": library_versions(),
    }
    gt_path = Path(folder) / "gt_mesh.obj"
    if gt_path.is_file():
        gt = Template.load(gt_path)
        if gt.verts.shape == result.vertices.shape:
            err = (result.vertices.detach().cpu() - gt.verts).norm(dim=-1)
            record["mean_vertex_error"] = float(err.mean())
            record["mean_vertex_error_fraction"] = float(err.mean()) / tmpl.shorter_side
    from sft.render.raycast import render_template

    rendered = render_template(tmpl, obs.camera, result.vertices.detach().cpu())
    comparison_figure(obs, rendered, out / "comparison.png", title=f"{method}: {result.message}")
    if result.info.get("history"):
        loss_curve(result.info["history"], out / "loss_curve.png", title=method)
    atomic_write_json(out / "result.json", record)
    summary = f"{method}: {'ok' if result.success else 'FAILED'} ({result.message})"
    if "mean_vertex_error" in record:
        summary += f", mean vertex error {record['mean_vertex_error']:.4f} ({100 * record['mean_vertex_error_fraction']:.2f}% of the shorter side)"
    return summary + f"; wrote {out}"


def comparison_figure(obs: Observation, rendered, path: str | os.PathLike, *, title: str = "") -> Path:
    """Two rows (observed, estimate) x three columns (RGB, depth, normals), as a PNG written atomically."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sft.io import atomic_write_bytes

    depth_obs = obs.depth[0].cpu().numpy()
    depth_est = rendered.depth[0, 0].cpu().numpy()
    valid = np.concatenate([depth_obs[depth_obs > 0], depth_est[depth_est > 0]])
    lo, hi = (valid.min(), valid.max()) if valid.size else (0.0, 1.0)
    rows = [
        ("observed", obs.rgb, depth_obs, obs.normals),
        ("estimate", rendered.rgb[0], depth_est, rendered.normals[0]),
    ]
    fig, axes = plt.subplots(2, 3, figsize=(9, 6.2))
    for r, (label, rgb, depth, normals) in enumerate(rows):
        axes[r, 0].imshow(rgb.permute(1, 2, 0).clamp(0, 1).cpu().numpy())
        axes[r, 1].imshow(np.ma.masked_where(depth <= 0, depth), cmap="viridis", vmin=lo, vmax=hi)
        n = normals.permute(1, 2, 0).cpu().numpy()
        axes[r, 2].imshow(np.where(np.abs(n).sum(-1, keepdims=True) > 0, (n + 1) / 2, 1.0))
        axes[r, 0].set_ylabel(label)
    for c, name in enumerate(("RGB", "depth", "normals")):
        axes[0, c].set_title(name)
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=80)
    plt.close(fig)
    return atomic_write_bytes(path, buf.getvalue())


def loss_curve(history: list[dict], path: str | os.PathLike, *, title: str = "") -> Path:
    """Total and per-term loss against iteration (log scale), as a PNG written atomically."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sft.io import atomic_write_bytes

    fig, ax = plt.subplots(figsize=(6, 3.6))
    for key in history[0]:
        values = np.array([h[key] for h in history], dtype=float)
        if np.all(values > 0):
            ax.semilogy(values, label=key, linewidth=2.0 if key == "total" else 1.0)
    ax.set_xlabel("iteration")
    ax.set_ylabel("loss (unweighted terms, weighted total)")
    ax.set_title(title)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=80)
    plt.close(fig)
    return atomic_write_bytes(path, buf.getvalue())
