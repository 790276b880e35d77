"""Track a sequence and write the results (what `sft track` does).

A sequence is a folder of observation folders (:func:`~sft.pipeline.track.sequence_folders`) or a
camera's RGB-D files (:func:`~sft.rgbd.sequence.raw_sequence_files`: ``color/`` and ``depth/``
numbered images with ``intrinsics.json``, or numbered folders of a camera's files). A camera's
frames are prepared as ``sft fit`` prepares one, with the table frame, scale and crop found on the
first frame kept for all (:class:`~sft.rgbd.sequence.RawSequence`).

Outputs in ``out``:

- ``meshes/<frame>.obj``: the estimate of every frame (with its material and texture); in metres
  in the table frame for a camera's files (as ``sft fit`` writes them), else in template units;
- ``track.npz``: ``vertices`` (T, V, 3) float32 in template units (the observations' world frame),
  ``silhouette_iou``, ``depth_residual`` (median, template units; NaN where not judged),
  ``seconds`` (T,) float32, ``reinitialised`` and ``skipped`` (T,) bool, ``frames`` (T,) the
  frames' names, ``metres_per_unit`` (1 for observation folders);
- ``result.json``: the settings, the template, one entry per frame (its name, message,
  re-initialisation and its reasons, scores, seconds; for a camera's files its preparation and,
  beside a simulated sensor's ``truth.json``, its error in the camera frame) and a summary; for a
  camera's files also the preparation settings, the sequence's camera (``sequence_camera``) and
  ``world_to_camera_metres``;
- ``observations/<frame>/``: for a camera's files, each frame's prepared observation (refit one
  with ``sft fit``);
- ``overlay.gif``: each frame's colour image (or depth, without colour) with the estimate drawn
  over it.

``track.npz`` and ``result.json`` are rewritten (atomically) after every frame, so a crash loses at
most the frame in progress, and a second run with the same sequence, template and settings goes on
after the last frame written.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from sft.errors import InputError
from sft.io import atomic_save_npz, atomic_write_bytes, atomic_write_json, read_json
from sft.pipeline.folder import load_template
from sft.pipeline.track import TrackSettings, sequence_folders, track
from sft.rgbd.sequence import PrepareSettings, RawSequence, SequenceCamera, raw_sequence_files
from sft.template import Template
from sft.versions import library_versions

__all__ = ["track_folder", "overlay_frame"]


def _resume_state(out: Path, names: list[str], template: Template, settings: TrackSettings,
                  preparation: dict | None) -> tuple[int, list, dict, dict]:
    """``(frames done, their per-frame entries, their arrays, the earlier record)`` of an earlier
    run in ``out`` with the same frames, template and settings; ``(0, [], {}, {})`` when there is none.

    Raises:
        InputError: ``out`` holds a track of something else (other frames, template or settings).
    """
    result_path, npz_path = out / "result.json", out / "track.npz"
    if not result_path.is_file() or not npz_path.is_file():
        return 0, [], {}, {}
    old = read_json(result_path, "track result")
    same = (isinstance(old, dict) and old.get("settings") == settings.to_dict()
            and old.get("preparation") == preparation
            and old.get("template", {}).get("num_verts") == template.num_verts
            and old.get("template", {}).get("digest") == template_digest(template)
            and [f["name"] for f in old.get("frames", [])] == names[: len(old.get("frames", []))])
    if not same:
        raise InputError(f"{out}: holds a track of other frames, another template or other settings; "
                         "pass --overwrite to track again, or choose another --out")
    try:
        with np.load(npz_path, allow_pickle=False) as data:
            arrays = {k: np.array(data[k]) for k in data.files}
    except (OSError, ValueError, KeyError, EOFError):
        return 0, [], {}, {}  # unreadable: track again from the start
    done = min(len(old["frames"]), len(arrays.get("vertices", [])))
    return done, old["frames"][:done], {k: v[:done] for k, v in arrays.items() if np.ndim(v) > 0}, old


def template_digest(template: Template) -> str:
    import hashlib

    h = hashlib.blake2b(digest_size=12)
    for t in (template.verts, template.faces, template.uvs, template.texture):
        h.update(np.ascontiguousarray(t.numpy()).tobytes())
    return h.hexdigest()


def track_folder(sequence: str | os.PathLike, out: str | os.PathLike, *, template: str | os.PathLike | Template | None = None,
                 settings: TrackSettings | None = None, prepare: PrepareSettings | None = None,
                 skip_bad_frames: bool = False, overwrite: bool = False, overlay: bool = True,
                 progress: bool = True) -> str:
    """Track the frames of ``sequence`` (observation folders, or a camera's files prepared with
    ``prepare``) and write the results to ``out`` (see the module notes); returns a summary line.

    Raises:
        InputError: an unusable sequence (empty, a gap in the numbering), template or settings; a
            frame that fails to load or was seen by another camera (without ``skip_bad_frames``),
            named by its folder; ``out`` holding another track (without ``overwrite``).
    """
    import shutil

    settings = TrackSettings() if settings is None else settings
    if not isinstance(settings, TrackSettings):
        raise InputError(f"settings must be a TrackSettings, got {type(settings).__name__}")
    prepare = PrepareSettings() if prepare is None else prepare
    if not isinstance(prepare, PrepareSettings):
        raise InputError(f"prepare must be a PrepareSettings, got {type(prepare).__name__}")
    raw = raw_sequence_files(sequence)
    folders = sequence_folders(sequence) if raw is None else None
    names = [f.name for f in (folders if raw is None else raw)]
    tmpl = load_template(template)
    out = Path(out)
    if overwrite and out.exists():
        for name in ("track.npz", "result.json", "overlay.gif"):
            (out / name).unlink(missing_ok=True)
        for name in ("meshes", "observations"):
            shutil.rmtree(out / name, ignore_errors=True)
    out.mkdir(parents=True, exist_ok=True)
    preparation = None if raw is None else prepare.to_dict()
    done, entries, arrays, old = _resume_state(out, names, tmpl, settings, preparation)
    columns = {k: list(arrays.get(k, [])) for k in ("vertices", "silhouette_iou", "depth_residual", "seconds",
                                                   "reinitialised", "skipped")}
    # Only frames that were tracked (not skipped) carry the motion on.
    previous = [torch.from_numpy(columns["vertices"][k]) for k in range(len(entries)) if not entries[k]["skipped"]][-2:]
    record = {"sequence": str(Path(sequence).resolve()), "input": "observation folders" if raw is None else "camera files",
              "settings": settings.to_dict(), "preparation": preparation,
              "template": {"name": tmpl.name, "num_verts": tmpl.num_verts, "digest": template_digest(tmpl)},
              "versions": library_versions(), "threads": torch.get_num_threads(), "frames": entries}
    source = None
    if raw is None:
        frames: list = folders
    else:
        camera = SequenceCamera.from_dict(old["sequence_camera"]) if old.get("sequence_camera") else None
        source = RawSequence(raw, tmpl, prepare, camera=camera)
        frames = list(source)
        if camera is not None:
            _camera_record(record, camera)
    results = track(frames[done:], tmpl, settings, previous=previous, skip_bad_frames=skip_bad_frames,
                    progress=progress) if done < len(frames) else ()
    for result in results:
        k = done + result.info["frame"]
        quality = result.info["quality"] or {}
        verts = result.vertices.detach().cpu().float()
        entry = {"name": names[k], "index": k, "message": result.message,
                 "reinitialised": bool(result.info["reinitialised"]), "repaired": bool(result.info.get("repaired")),
                 "reasons": result.info["reasons"], "skipped": result.info["skipped"], "seconds": result.info["seconds"],
                 "evaluations": result.info["evaluations"], "quality": result.info["quality"],
                 "tracked_quality": result.info["tracked_quality"]}
        scale = 1.0
        if source is not None and source.camera is not None:
            scale = source.camera.metres_per_unit
            if "sequence_camera" not in record:  # the first frame prepared has just set it
                _camera_record(record, source.camera)
            if result.success:
                _raw_frame_outputs(out, raw[k], source, verts, entry)
        if result.success:
            tmpl.save(out / "meshes" / f"{names[k]}.obj", verts=verts * scale)
        columns["vertices"].append(verts.numpy())
        columns["silhouette_iou"].append(quality.get("silhouette_iou", float("nan")))
        residual = quality.get("depth_residual_median")
        columns["depth_residual"].append(float("nan") if residual is None else residual)
        columns["seconds"].append(result.info["seconds"])
        columns["reinitialised"].append(bool(result.info["reinitialised"]))
        columns["skipped"].append(result.info["skipped"] is not None)
        entries.append(entry)
        _write(out, columns, names[: len(entries)], record)
    record["summary"] = _summary(entries)
    atomic_write_json(out / "result.json", record)
    if overlay:
        shown = folders if raw is None else [out / "observations" / n for n in names]
        write_overlay(out / "overlay.gif", shown, tmpl, np.stack(columns["vertices"]), columns["skipped"])
    s = record["summary"]
    return (f"tracked {s['frames']} frames: {s['reinitialised']} re-initialised after the first, {s['skipped']} "
            f"skipped, median {s['ms_per_tracked_frame_median']:.0f} ms per tracked frame; wrote {out}")


def _camera_record(record: dict, camera: SequenceCamera) -> None:
    record["sequence_camera"] = camera.to_dict()
    record["metres_per_unit"], record["mesh_units"] = camera.metres_per_unit, "metres"
    record["world_to_camera_metres"] = [list(r) for r in camera.world_to_camera]


def _raw_frame_outputs(out: Path, files, source: RawSequence, verts: torch.Tensor, entry: dict) -> None:
    """A camera frame's prepared observation (``observations/<name>/``), its preparation record
    and, beside a simulated sensor's ``truth.json``, its error in the camera frame."""
    from sft.pipeline.folder import sensor_truth_error

    info = source.info.get(files.name, {})
    if source.last is not None and source.last[0] == files.name:
        source.last[1].observation.save(out / "observations" / files.name)
    scene = info.get("scene", {})
    entry["preparation"] = {"outside_crop": info.get("outside_crop"), "mask_pixels": scene.get("mask_pixels"),
                            "first": bool(info.get("first", False)), "seconds": info.get("seconds")}
    camera = source.camera
    w2c = torch.tensor(camera.world_to_camera, dtype=torch.float64)
    truth = sensor_truth_error(Path(files.depth).parent / "truth.json", verts.double() * camera.metres_per_unit, w2c,
                               source.template)
    if truth:
        entry["truth"] = truth


def _write(out: Path, columns: dict, names: list[str], record: dict) -> None:
    atomic_save_npz(out / "track.npz", vertices=np.stack(columns["vertices"]).astype(np.float32),
                    metres_per_unit=np.float64(record.get("metres_per_unit", 1.0)),
                    silhouette_iou=np.asarray(columns["silhouette_iou"], np.float32),
                    depth_residual=np.asarray(columns["depth_residual"], np.float32),
                    seconds=np.asarray(columns["seconds"], np.float32),
                    reinitialised=np.asarray(columns["reinitialised"], bool),
                    skipped=np.asarray(columns["skipped"], bool), frames=np.asarray(names))
    atomic_write_json(out / "result.json", record)


def _summary(entries: list[dict]) -> dict:
    tracked = [e["seconds"] for e in entries if not e["reinitialised"] and not e["skipped"]]
    return {"frames": len(entries),
            "reinitialised": sum(e["reinitialised"] for e in entries[1:]),
            "repaired": sum(bool(e.get("repaired")) for e in entries),
            "skipped": sum(e["skipped"] is not None for e in entries),
            "ms_per_tracked_frame_median": 1000.0 * float(np.median(tracked)) if tracked else float("nan")}


def overlay_frame(obs, template: Template, verts: torch.Tensor) -> np.ndarray:
    """(H', W', 3) uint8: the observed colour image (the depth in grey without colour), with the
    estimate's silhouette tinted by its normals and its outline drawn; images under 256 pixels
    are enlarged by a whole factor (H' = k H)."""
    import cv2

    from sft.plotting import depth_image
    from sft.render.raycast import render_template

    if obs.has_rgb:
        base = (obs.rgb.permute(1, 2, 0).clamp(0, 1).cpu().numpy() * 255).astype(np.uint8)
    else:
        base = (depth_image(obs.depth[0]) * 255).astype(np.uint8)
    r = render_template(template, obs.camera, verts)
    mask = r.mask[0, 0].numpy()
    tint = ((r.normals[0].permute(1, 2, 0).numpy() + 1.0) * 127.5).astype(np.uint8)
    img = base.copy()
    img[mask] = (0.5 * base[mask] + 0.5 * tint[mask]).astype(np.uint8)
    up = max(1, 256 // min(img.shape[:2]))  # small working images are enlarged to be seen
    if up > 1:
        img = cv2.resize(img, None, fx=up, fy=up, interpolation=cv2.INTER_NEAREST)
        mask = cv2.resize(mask.astype(np.uint8), None, fx=up, fy=up, interpolation=cv2.INTER_NEAREST).astype(bool)
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(img, contours, -1, (255, 64, 0), 1)
    return img


def write_overlay(path: Path, frames: list[Path], template: Template, vertices: np.ndarray, skipped: list[bool],
                  *, fps: float = 10.0) -> Path:
    """An animated GIF (imageio) of :func:`overlay_frame` for every frame not skipped, written atomically."""
    import imageio.v3 as iio

    from sft.observation import Observation

    images = []
    for folder, verts, skip in zip(frames, vertices, skipped):
        if skip:
            continue
        images.append(overlay_frame(Observation.load(folder), template, torch.from_numpy(np.asarray(verts))))
    if not images:
        return path
    data = iio.imwrite("<bytes>", np.stack(images), extension=".gif", duration=1000.0 / fps, loop=0)
    return atomic_write_bytes(path, data)
