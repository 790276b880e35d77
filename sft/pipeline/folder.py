"""Fit an observation folder and write the results (what `sft fit` does).

Outputs in ``out``: ``mesh.obj`` (+ material and texture), ``result.json`` (method, settings,
success, timings, versions, the inputs used, and the vertex error when the folder holds
``gt_mesh.obj``) and ``comparison.png`` (observed against rendered RGB, depth and normals).

A depth-only input (an observation folder without ``rgb.png``, or a camera's depth without its
colour image) is fitted without colour terms; ``result.json`` says so (``inputs_used.rgb`` false
and ``colour_terms``), and a method that needs colour is refused before anything is written.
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

__all__ = ["fit_folder", "fit_rgbd", "load_template", "write_results"]

RESULT_FILES = ("mesh.obj", "result.json", "comparison.png")

# result.json's ``colour_terms`` for a depth-only input.
NO_COLOUR_NOTE = ("off: depth-only input (no colour image); no texture matches (so no landmarks, and no convex-sft "
                  "start), the refinement's rgb, rgb_coarse and flow terms off, DeformNet given a grey cloth, and "
                  "the placements' half turn chosen by silhouette and depth alone (which way round the texture lies "
                  "is not observable: compare errors up to the cloth's symmetries, mean_vertex_error_symmetric)")


def fit_folder(
    folder: str | os.PathLike,
    out: str | os.PathLike,
    *,
    template: str | os.PathLike | Template | None = None,
    method: str = "hybrid",
    settings=None,
    overwrite: bool = False,
    mask_from_depth: bool = False,
    clean: bool = True,
) -> str:
    """Load ``folder``, fit it with ``method`` (its ``settings``: an object, a mapping, or None for
    the defaults) and write the results to ``out``; returns a summary line.

    A folder without ``mask.png`` whose depth holds a table plane (the camera pose's z = 0, or found
    by RANSAC) has its cloth segmented (:func:`sft.rgbd.posed.find_cloth_mask`); otherwise, and
    always with ``mask_from_depth``, every pixel of valid depth is cloth. ``result.json``'s
    ``inputs_used.mask`` says which, and ``warnings`` (also in the summary line) when the valid
    depth covers the whole image and no table was found. Such a folder whose depth is a camera's
    frame (it reaches the image's edges) has its depth cleaned first, as the real-camera path
    cleans one (``clean=False``: as given); ``segmentation.cleaned`` says whether it was.

    Raises:
        InputError: an unusable folder, template or settings, or ``out`` already holding results
            (without ``overwrite``); nothing is written then.
    """
    from sft.pipeline.registry import check_colour, method_settings

    out = Path(out)
    _refuse_overwrite(out, overwrite)
    settings = method_settings(method, settings)
    obs = Observation.load(folder)
    check_colour(method, obs.has_rgb)
    tmpl = load_template(template)
    folder = Path(folder)
    has_normals = (folder / "normals.png").is_file()
    mask_source, warnings, segmentation = "mask.png", [], None
    if not (folder / "mask.png").is_file():
        mask_source = "from valid depth (--mask-from-depth)" if mask_from_depth else "from valid depth"
        if not mask_from_depth:
            from sft.rgbd.posed import masked_posed_observation

            obs, found = masked_posed_observation(obs, tmpl, normals_from_depth=not has_normals, clean=clean)
            mask_source, segmentation = found.source, found.info
            warnings += [found.warning] if found.warning else []
    result = fit(obs, tmpl, method=method, settings=settings)
    record = {"observation": str(folder.resolve()),
              "inputs_used": _inputs_used(obs, normals="normals.png" if has_normals else "from depth", mask=mask_source)}
    if segmentation is not None:
        record["segmentation"] = segmentation
    if warnings:
        record["warnings"] = warnings
    gt_path = folder / "gt_mesh.obj"
    truth = None
    if gt_path.is_file():
        gt = Template.load(gt_path)
        if gt.verts.shape == result.vertices.shape:
            truth = gt.verts
            record.update(_vertex_errors(result.vertices.detach().cpu(), truth, tmpl))
    return write_results(out, obs, tmpl, result, method=method, record=record, truth=truth)


def _inputs_used(obs: Observation, **sources: str) -> dict:
    """result.json's ``inputs_used``: whether the fit had colour and valid depth, and ``sources``
    (where the normals and the mask came from, when known)."""
    return {"rgb": obs.has_rgb, "depth": bool(obs.valid.any()), **sources}


def _vertex_errors(estimate: torch.Tensor, truth: torch.Tensor, tmpl: Template, *, unit: float = 1.0) -> dict:
    """Mean vertex error of ``estimate`` against ``truth`` (both (V, 3), in the same frame), raw and
    up to the flat template's symmetries (the minimum over its relabellings,
    :func:`sft.classical.folds.symmetric_relabelings`), in template units (lengths / ``unit``) and as
    fractions of the shorter side."""
    from sft.classical.folds import symmetric_relabelings

    raw = float((estimate - truth).norm(dim=-1).mean()) / unit
    symmetric = min([raw] + [float((v - truth).norm(dim=-1).mean()) / unit for v in symmetric_relabelings(estimate, tmpl)])
    side = tmpl.shorter_side
    return {"mean_vertex_error": raw, "mean_vertex_error_fraction": raw / side,
            "mean_vertex_error_symmetric": symmetric, "mean_vertex_error_symmetric_fraction": symmetric / side}


def fit_rgbd(
    rgb: str | os.PathLike | None,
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

    ``rgb`` None: a depth-only frame, segmented from depth alone (what stands above the table
    plane, :mod:`sft.rgbd.scene`) and fitted without colour terms.

    Args:
        metres_per_unit: the template's scale; default 1 (a metric template, e.g. from
            ``sft template grid``) unless ``fit_scale``.
    """
    from sft.pipeline.registry import check_colour, method_settings
    from sft.rgbd.io import read_rgbd
    from sft.rgbd.prepare import prepare_rgbd

    out = Path(out)
    _refuse_overwrite(out, overwrite)
    settings = method_settings(method, settings)
    check_colour(method, rgb is not None)
    tmpl = load_template(template)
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
    segmented = "segmented from colour and depth" if obs.has_rgb else "segmented from depth (above the table plane)"
    record = {"inputs": {"rgb": None if rgb is None else str(Path(rgb).resolve()), "depth": str(Path(depth).resolve()),
                         "intrinsics": str(Path(intrinsics).resolve()), "depth_scale": depth_scale},
              "inputs_used": _inputs_used(obs, normals="from depth", mask=segmented),
              "metres_per_unit": mpu, "mesh_units": "metres", "world_to_camera_metres": w2c.tolist(),
              "preparation": prepared.info}
    truth_path = Path(depth if rgb is None else rgb).parent / "truth.json"
    record.update(sensor_truth_error(truth_path, result.vertices.detach().cpu().double() * mpu, w2c, tmpl))
    return write_results(out, obs, tmpl, result, method=method, record=record, mesh_scale=mpu)


def sensor_truth_error(path: Path, verts_m: torch.Tensor, world_to_camera_m: torch.Tensor, tmpl: Template) -> dict:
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
    return {"mean_vertex_error_m": err, **_vertex_errors(est_cam, gt_cam, tmpl, unit=mpu), "true_metres_per_unit": mpu}


def load_template(template: str | os.PathLike | Template | None) -> Template:
    """``template`` itself, the mesh file it names, or the 4 x 6 grid when None."""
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
    summary line, its ``inputs_used`` the images the fit had (from ``obs`` unless ``record`` says
    more), and for a depth-only ``obs`` its ``colour_terms`` say that they were off."""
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
        "threads": torch.get_num_threads(),  # the torch threads its seconds were taken with
        "schema_version": 1,  # of sft/schemas/result.schema.json
        "inputs_used": _inputs_used(obs),
        **(record or {}),
    }
    if not obs.has_rgb:
        record["colour_terms"] = NO_COLOUR_NOTE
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
        if not obs.has_rgb and "mean_vertex_error_symmetric" in record:  # without colour only this one means much
            summary += f", {record['mean_vertex_error_symmetric']:.4f} up to the cloth's symmetries"
    if not obs.has_rgb:
        summary += "; depth only: colour terms off"
    for warning in record.get("warnings", []):
        summary += f"; WARNING: {warning}"
    return summary + f"; wrote {out}"
