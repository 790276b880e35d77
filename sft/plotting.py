"""Figures as PNG files, drawn with matplotlib's object-oriented API (``Figure`` + ``FigureCanvasAgg``):
no pyplot state and no change to the user's matplotlib backend."""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np

from sft.io import atomic_write_bytes
from sft.observation import Observation

__all__ = ["new_figure", "save_png", "comparison_figure", "depth_image", "loss_curve"]


def new_figure(nrows: int = 1, ncols: int = 1, *, figsize: tuple[float, float], squeeze: bool = True, **subplot_kw):
    """``(figure, axes)``: a figure that belongs to no pyplot window, with ``nrows x ncols`` axes."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize)
    FigureCanvasAgg(fig)  # layout and saving need a canvas; Agg draws off-screen
    axes = fig.subplots(nrows, ncols, squeeze=squeeze, **subplot_kw)
    return fig, axes


def save_png(fig, path: str | os.PathLike, *, dpi: int = 80, **savefig_kw) -> Path:
    """Write ``fig`` (from :func:`new_figure`) to ``path`` as a PNG, atomically."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, **savefig_kw)
    return atomic_write_bytes(path, buf.getvalue())


def comparison_figure(obs: Observation, rendered, path: str | os.PathLike, *, title: str = "") -> Path:
    """Two rows (observed, estimate) x three columns (RGB, depth, normals), as a PNG written atomically.
    A depth-only observation has no RGB to show: its RGB panel shows the observed depth in grey."""
    depth_obs = obs.depth[0].cpu().numpy()
    depth_est = rendered.depth[0, 0].cpu().numpy()
    valid = np.concatenate([depth_obs[depth_obs > 0], depth_est[depth_est > 0]])
    lo, hi = (valid.min(), valid.max()) if valid.size else (0.0, 1.0)
    rows = [
        ("observed", obs.rgb if obs.has_rgb else None, depth_obs, obs.normals),
        ("estimate", rendered.rgb[0], depth_est, rendered.normals[0]),
    ]
    fig, axes = new_figure(2, 3, figsize=(9, 6.2))
    for r, (label, rgb, depth, normals) in enumerate(rows):
        if rgb is None:
            axes[r, 0].imshow(depth_image(depth))
        else:
            axes[r, 0].imshow(rgb.permute(1, 2, 0).clamp(0, 1).cpu().numpy())
        axes[r, 1].imshow(np.ma.masked_where(depth <= 0, depth), cmap="viridis", vmin=lo, vmax=hi)
        n = normals.permute(1, 2, 0).cpu().numpy()
        axes[r, 2].imshow(np.where(np.abs(n).sum(-1, keepdims=True) > 0, (n + 1) / 2, 1.0))
        axes[r, 0].set_ylabel(label)
    for c, name in enumerate(("RGB" if obs.has_rgb else "no RGB (depth shown)", "depth", "normals")):
        axes[0, c].set_title(name)
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return save_png(fig, path)


def depth_image(depth) -> np.ndarray:
    """(H, W, 3) float grey picture of a (H, W) z-depth (array or tensor, 0 = invalid): near is
    light, far dark, invalid pixels white; what a depth-only observation shows in place of RGB."""
    d = np.asarray(depth.detach().cpu() if hasattr(depth, "detach") else depth, dtype=np.float64)
    valid = d > 0
    grey = np.ones_like(d)
    if valid.any():
        lo, hi = d[valid].min(), d[valid].max()
        grey[valid] = 0.85 - 0.7 * (d[valid] - lo) / max(hi - lo, 1e-12)
    return np.repeat(grey[..., None], 3, axis=-1)


def loss_curve(history: list[dict], path: str | os.PathLike, *, title: str = "") -> Path:
    """Total and per-term loss against iteration (log scale), as a PNG written atomically."""
    fig, ax = new_figure(figsize=(6, 3.6))
    for key in history[0]:
        values = np.array([h[key] for h in history], dtype=float)
        if np.all(values > 0):
            ax.semilogy(values, label=key, linewidth=2.0 if key == "total" else 1.0)
    ax.set_xlabel("iteration")
    ax.set_ylabel("loss (unweighted terms, weighted total)")
    ax.set_title(title)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    return save_png(fig, path)
