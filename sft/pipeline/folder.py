"""Fit an observation folder and write the results (what `sft fit` does).

Outputs in ``out``: ``mesh.obj`` (+ material and texture), ``result.json`` (method, settings,
success, timings, versions, and the vertex error when the folder holds ``gt_mesh.obj``) and
``comparison.png`` (observed against rendered RGB, depth and normals).
"""

from __future__ import annotations

import os
from pathlib import Path

import torch

from sft.errors import InputError
from sft.pipeline.registry import fit
from sft.plotting import comparison_figure, loss_curve
from sft.versions import library_versions
from sft.io import atomic_write_json
from sft.observation import Observation
from sft.template import Template

__all__ = ["fit_folder", "fit_rgbd", "write_results"]

RESULT_FILES = ("mesh.obj", "result.json", "comparison.png")


def fit_folder(
    folder: str | os.PathLike,
    out: str | os.PathLike,
    *,
    template: str | os.PathLike | Template | None = None,
    method: str = "hybrid",
    settings=None,
    overwrite: bool = False,
) -> str:
    """Load ``folder``, fit it with ``method`` (its ``settings``: an object, a mapping, or None for
    the defaults) and write the results to ``out``; returns a summary line.

    Raises:
        InputError: an unusable folder, template or settings, or ``out`` already holding results
            (without ``overwrite``); nothing is written then.
    """
    from sft.pipeline.registry import method_settings

    out = Path(out)
    _refuse_overwrite(out, overwrite)
    settings = method_settings(method, settings)
    obs = Observation.load(folder)
    tmpl = _template(template)
    result = fit(obs, tmpl, method=method, settings=settings)
    record = {"observation": str(Path(folder).resolve())}
    gt_path = Path(folder) / "gt_mesh.obj"
    truth = None
    if gt_path.is_file():
        gt = Template.load(gt_path)
        if gt.verts.shape == result.vertices.shape:
            truth = gt.verts
            err = (result.vertices.detach().cpu() - truth).norm(dim=-1)
            record["mean_vertex_error"] = float(err.mean())
            record["mean_vertex_error_fraction"] = float(err.mean()) / tmpl.shorter_side
    return write_results(out, obs, tmpl, result, method=method, record=record, truth=truth)


def fit_rgbd(
    rgb: str | os.PathLike,
    depth: str | os.PathLike,
    intrinsics: str | os.PathLike,
    out: str | os.PathLike,
    *,
    template: str | os.PathLike | Template | None = None,
    method: str = "hybrid",
    overwrite: bool = False,
    depth_scale: float = 1000.0,
    depth_intrinsics: str | os.PathLike | None = None,
    depth_to_color: str | os.PathLike | None = None,
    metres_per_unit: float | None = None,
    fit_scale: bool = False,
    clean: bool = True,
    align: bool = True,
    calibrate_focal: bool = True,
    working_size: int | None = 128,
    settings=None,
) -> str:
    """Fit a camera's colour + depth files (what `sft fit --rgb --depth --intrinsics` does).

    The frame is cleaned and segmented (:func:`sft.rgbd.prepare.prepare_rgbd`); the observation made
    from it is kept in ``out/observation`` (re-fit it with ``sft fit out/observation``). ``mesh.obj``
    is in metres, in the table frame found; ``result.json`` holds that frame's ``world_to_camera``
    (metres) and ``metres_per_unit``.

    Args:
        metres_per_unit: the template's scale; default 1 (a metric template, e.g. from
            ``sft template grid``) unless ``fit_scale``.
    """
    from sft.pipeline.registry import method_settings
    from sft.rgbd.io import read_rgbd
    from sft.rgbd.prepare import prepare_rgbd

    out = Path(out)
    _refuse_overwrite(out, overwrite)
    settings = method_settings(method, settings)
    tmpl = _template(template)
    frame = read_rgbd(rgb, depth, intrinsics, depth_scale=depth_scale, depth_intrinsics=depth_intrinsics,
                      depth_to_color=depth_to_color)
    prepared = prepare_rgbd(frame, tmpl, metres_per_unit=1.0 if metres_per_unit is None else metres_per_unit,
                            fit_scale=fit_scale, clean=clean, align=align,
                            calibrate_focal=calibrate_focal, working_size=working_size)
    obs = prepared.observation
    obs.save(out / "observation")
    result = fit(obs, tmpl, method=method, settings=settings)
    mpu = prepared.metres_per_unit
    w2c = obs.camera.world_to_camera[0].double().clone()
    w2c[:3, 3] *= mpu
    record = {"inputs": {"rgb": str(Path(rgb).resolve()), "depth": str(Path(depth).resolve()),
                         "intrinsics": str(Path(intrinsics).resolve()), "depth_scale": depth_scale},
              "metres_per_unit": mpu, "mesh_units": "metres", "world_to_camera_metres": w2c.tolist(),
              "preparation": prepared.info}
    record.update(_sensor_truth_error(Path(rgb).parent / "truth.json", result.vertices.detach().cpu().double() * mpu, w2c, tmpl))
    return write_results(out, obs, tmpl, result, method=method, record=record, mesh_scale=mpu)


def _sensor_truth_error(path: Path, verts_m: torch.Tensor, world_to_camera_m: torch.Tensor, tmpl: Template) -> dict:
    """Vertex errors against a simulated sensor's ``truth.json`` (:mod:`sft.rgbd.sensor`), compared
    in the camera frame (the table frame found need not be the one simulated)."""
    from sft.io import read_json

    if not path.is_file():
        return {}
    truth = read_json(path)
    gt = torch.tensor(truth["cloth_verts"], dtype=torch.float64)
    if gt.shape != verts_m.shape:
        return {}
    t_w2c = torch.tensor(truth["world_to_camera"], dtype=torch.float64)
    gt_cam = gt @ t_w2c[:3, :3].T + t_w2c[:3, 3]
    est_cam = verts_m @ world_to_camera_m[:3, :3].T + world_to_camera_m[:3, 3]
    err = float((est_cam - gt_cam).norm(dim=-1).mean())
    mpu = float(truth["metres_per_unit"])
    return {"mean_vertex_error_m": err, "mean_vertex_error": err / mpu,
            "mean_vertex_error_fraction": err / mpu / tmpl.shorter_side, "true_metres_per_unit": mpu}


def _template(template: str | os.PathLike | Template | None) -> Template:
    if template is None:
        return Template.grid()
    return template if isinstance(template, Template) else Template.load(template)


def _refuse_overwrite(out: Path, overwrite: bool) -> None:
    if not overwrite and any((out / name).exists() for name in (*RESULT_FILES, "observation")):
        raise InputError(f"{out}: already holds fit results; pass --overwrite to replace them")


def write_results(out: str | os.PathLike, obs: Observation, tmpl: Template, result, *, method: str,
                  record: dict | None = None, mesh_scale: float = 1.0, truth=None) -> str:
    """Write ``mesh.obj`` (vertices x ``mesh_scale``), ``comparison.png``, the loss curve, the 3D
    view (``view.html`` and ``mesh.png``, :func:`sft.pipeline.view.write_view`, coloured by the
    error against ``truth`` (V, 3) when given) and, last, ``result.json`` of one fit; returns the
    summary line. ``result.json``'s ``settings`` are the
    method's settings as JSON (``sft fit --settings result.json`` reproduces the fit), its ``quality``
    :func:`sft.pipeline.quality.fit_quality` of the final mesh (None for a failed fit), named in the
    summary line."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tmpl.save(out / "mesh.obj", verts=result.vertices.detach().cpu() * mesh_scale)
    record = {
        "method": method,
        "settings": result.settings,
        "success": result.success,
        "message": result.message,
        "info": result.info,
        "template": tmpl.name,
        "num_verts": tmpl.num_verts,
        "versions": library_versions(),
        "schema_version": 1,  # of sft/schemas/result.schema.json
        **(record or {}),
    }
    from sft.pipeline.quality import fit_quality

    record["quality"] = fit_quality(obs, tmpl, result.vertices) if result.success else None
    from sft.render.raycast import render_template

    rendered = render_template(tmpl, obs.camera, result.vertices.detach().cpu())
    comparison_figure(obs, rendered, out / "comparison.png", title=f"{method}: {result.message}")
    if result.info.get("history"):
        loss_curve(result.info["history"], out / "loss_curve.png", title=method)
    from sft.pipeline.view import write_view

    write_view(out, obs, tmpl, result, truth=truth, title=f"{method}: {result.message}")
    atomic_write_json(out / "result.json", record)  # last: a folder with result.json holds a whole fit
    summary = f"{method}: {'ok' if result.success else 'FAILED'} ({result.message})"
    quality = record["quality"]
    if quality is not None:
        summary += ", quality good" if quality["quality"] == "good" else f", quality POOR ({'; '.join(quality['reasons'])})"
    if "mean_vertex_error" in record:
        summary += f", mean vertex error {record['mean_vertex_error']:.4f} ({100 * record['mean_vertex_error_fraction']:.2f}% of the shorter side)"
    return summary + f"; wrote {out}"
