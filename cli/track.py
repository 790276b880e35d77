"""`sft track`: follow a cloth over a sequence of observation folders."""

from __future__ import annotations

from pathlib import Path

import click

from sft_cli._settings import apply_threads, threads_option

__all__ = ["track_command"]

_PATH = click.Path(path_type=Path)


@click.command("track")
@click.argument("sequence", type=_PATH, required=False)
@click.option("--template", "template_path", default=None, type=_PATH, help="Template mesh (OBJ/PLY with UVs); default: the 4 x 6 grid.")
@click.option("--out", default=Path("sft-track"), show_default=True, type=_PATH, help="Output folder.")
@click.option("--skip-bad-frames", is_flag=True, help="Skip a frame that fails to load or was seen by another camera "
              "(recorded as skipped) instead of stopping.")
@click.option("--overwrite", is_flag=True, help="Track again from the first frame instead of resuming.")
@click.option("--no-overlay", is_flag=True, help="Do not write overlay.gif.")
@click.option("--set", "assignments", multiple=True, metavar="KEY=VALUE",
              help="Change one tracker setting, e.g. --set gauss_newton.steps=6 or --set solver=render (repeatable; values as JSON).")
@click.option("--settings", "settings_file", default=None, type=_PATH,
              help="JSON file of tracker settings (a track's result.json works as it is).")
@click.option("--show-settings", is_flag=True, help="Print the tracker's settings as JSON and exit.")
@click.option("--device", default=None, metavar="DEVICE", help="Run the single-frame fits, the settling and the repairs there "
              "(cpu, cuda); the default Gauss-Newton solver runs on the CPU.")
@click.option("--depth-scale", default=1000.0, show_default=True, help="A camera's files: depth PNG units per metre.")
@click.option("--scale", "metres_per_unit", default=1.0, show_default=True, type=float,
              help="A camera's files: metres per template unit (1: a metric template).")
@click.option("--fit-scale", is_flag=True, help="A camera's files: estimate the template's scale on the first frame.")
@click.option("--no-clean", is_flag=True, help="A camera's files: skip depth cleaning.")
@click.option("--no-align", is_flag=True, help="A camera's files: trust the depth-to-colour registration as given.")
@click.option("--no-focal-check", is_flag=True, help="A camera's files: trust the focal length as given.")
@click.option("--segmentation-resolution", default=0.0, show_default=True, type=float,
              help="A camera's files: segment each frame after the first at this many times the working image's "
              "resolution (2: about half a 640 x 480 frame's size, about twice as fast, for a little more error); "
              "0: at the camera's own.")
@threads_option
def track_command(sequence, template_path, out, skip_bad_frames, overwrite, no_overlay, assignments, settings_file,
                  show_settings, device, depth_scale, metres_per_unit, fit_scale, no_clean, no_align, no_focal_check,
                  segmentation_resolution, threads) -> None:
    """Track the cloth over SEQUENCE, seen by one fixed camera: a folder of observation folders
    numbered in time order (frame_0000, frame_0001, ...; each as `sft fit` takes it), or a
    camera's RGB-D files: color/ and depth/ folders of numbered images beside intrinsics.json
    (depth/ alone for a depth-only camera), or numbered folders each holding rgb.png, depth.png
    and intrinsics.json. A camera's frames are cleaned and segmented as `sft fit` does; the table
    frame, scale and crop found on the first frame are kept for all.

    Writes OUT/meshes/<frame>.obj (metres, in the table frame, for a camera's files),
    OUT/track.npz (vertices (T, V, 3) and per-frame scores), OUT/result.json, OUT/overlay.gif and,
    for a camera's files, OUT/observations/<frame>/. The first frame is fitted by hybrid; each later one is
    refined from the motion model's prediction and scored; a poor score is first repaired by
    hybrid's refinement of the tracked estimate, and where that scores poorly too the frame is
    fitted again by hybrid (a re-initialisation; both logged per frame). track.npz and result.json are rewritten after
    every frame, and running the same command again resumes after the last frame written.

    \b
    Examples:
      sft track frames/ --out track-out
      sft track frames/ --template towel.obj --skip-bad-frames --out track-out
      sft track recording/ --template towel.obj --out track-out     (recording/color, recording/depth, intrinsics.json)
      sft track frames/ --set gauss_newton.max_steps=5 --set settle=false --out track-fast
      sft track frames/ --threads 1 --out track-out
      sft track --show-settings
    """
    from sft.io import read_json
    from sft.pipeline.track import TrackSettings
    from sft.pipeline.track_folder import track_folder
    from sft.rgbd.sequence import PrepareSettings
    from sft.settings import on_device

    data = None if settings_file is None else read_json(settings_file)
    if isinstance(data, dict) and "settings" in data and "frames" in data:  # a track's result.json
        data = data["settings"]
    settings = TrackSettings.from_dict(data) if data is not None else TrackSettings()
    settings = settings.override(list(assignments)) if assignments else settings
    settings = on_device(settings, device, name="--device")  # before any work: a missing GPU is refused here
    if show_settings:
        click.echo(settings.to_json())
        return
    if sequence is None:
        raise click.UsageError("give SEQUENCE, a folder of numbered observation folders or of a camera's files")
    apply_threads(threads)
    prepare = PrepareSettings(depth_scale=depth_scale, metres_per_unit=metres_per_unit, fit_scale=fit_scale,
                              clean=not no_clean, align=not no_align, calibrate_focal=not no_focal_check,
                              segmentation_resolution=segmentation_resolution)
    summary = track_folder(sequence, out, template=template_path, settings=settings, prepare=prepare,
                           skip_bad_frames=skip_bad_frames, overwrite=overwrite, overlay=not no_overlay)
    click.echo(summary)
