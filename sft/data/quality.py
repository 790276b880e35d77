"""Physical sanity of simulated cloth states: the quality report that `sft generate` prints.

Per sample: edge stretch against rest lengths, penetration below the table, self-intersecting
triangle pairs (Open3D), whether the cloth folds (some vertex above ``fold_height``), and the mean
displacement from the rest template. Per split: their maxima, means and fractions.
"""

from __future__ import annotations

import numpy as np

from sft.template import Template

__all__ = ["sample_quality", "summarize_quality"]


def sample_quality(verts: np.ndarray, template: Template, *, fold_height: float) -> dict[str, float]:
    """Quality figures of one state ``verts`` (V, 3) of ``template`` (checks from :mod:`sft.sim.checks`)."""
    from sft.sim.checks import edge_stretch, flipped_fraction, self_intersections

    edges = template.edges.numpy()
    rest = template.rest_edge_lengths.double().numpy()
    v = np.asarray(verts, np.float64)
    length = np.linalg.norm(v[edges[:, 0]] - v[edges[:, 1]], axis=1)
    faces = template.faces.numpy()
    return {
        "max_stretch": edge_stretch(v, template),
        "mean_abs_stretch": float(np.abs(length / rest - 1.0).mean()),
        "min_z": float(v[:, 2].min()),
        "self_intersections": int(len(self_intersections(v, faces))),
        "folds": bool(v[:, 2].max() > fold_height),
        "flipped_fraction": flipped_fraction(v, faces),
        "mean_displacement": float(np.linalg.norm(v - template.verts.double().numpy(), axis=1).mean()),
    }


def summarize_quality(per_sample: list[dict], *, radius: float, seconds: np.ndarray | None = None) -> dict:
    """Split statistics from :func:`sample_quality` records; ``radius`` is the simulator's flex radius."""
    if not per_sample:
        return {"samples": 0}
    col = {k: np.array([r[k] for r in per_sample]) for k in per_sample[0]}
    out = {
        "samples": len(per_sample),
        "max_edge_stretch": float(col["max_stretch"].max()),
        "mean_edge_stretch": float(col["mean_abs_stretch"].mean()),
        "min_z": float(col["min_z"].min()),
        "samples_below_table": int((col["min_z"] < -radius).sum()),
        "fraction_self_intersecting": float((col["self_intersections"] > 0).mean()),
        "fraction_folded": float(col["folds"].mean()),
        "fraction_flipped": float((col["flipped_fraction"] > 0.01).mean()),
        "mean_displacement": float(col["mean_displacement"].mean()),
    }
    if seconds is not None and len(seconds):
        out["seconds_per_sample"] = float(np.mean(seconds))
    return out
