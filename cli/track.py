"""`sft track`: follow a cloth over a sequence of observation folders."""

from __future__ import annotations

from pathlib import Path

import click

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
              help="Change one tracker setting, e.g. --set refine.iterations=20 (repeatable; values as JSON).")
@click.option("--settings", "settings_file", default=None, type=_PATH,
              help="JSON file of tracker settings (a track's result.json works as it is).")
@click.option("--show-settings", is_flag=True, help="Print the tracker's settings as JSON and exit.")
@click.option("--device", default=None, metavar="DEVICE", help="Run the refinements there (cpu, cuda).")
def track_command(sequence, template_path, out, skip_bad_frames, overwrite, no_overlay, assignments, settings_file,
                  show_settings, device) -> None:
    """Track the cloth over SEQUENCE, a folder of observation folders numbered in time order
    (frame_0000, frame_0001, ...; each as `sft fit` takes it, all seen by one fixed camera).

    Writes OUT/meshes/<frame>.obj, OUT/track.npz (vertices (T, V, 3) and per-frame scores),
    OUT/result.json and OUT/overlay.gif. The first frame is fitted by hybrid; each later one is
    refined from the motion model's prediction, scored, and fitted again by hybrid when its score
    is poor (a re-initialisation, logged per frame). track.npz and result.json are rewritten after
    every frame, and running the same command again resumes after the last frame written.

    \b
    Examples:
      sft track frames/ --out track-out
      sft track frames/ --template towel.obj --skip-bad-frames --out track-out
      sft track frames/ --set refine.iterations=10 --set settle=false --out track-fast
      sft track --show-settings
    """
    from sft.io import read_json
    from sft.pipeline.track import TrackSettings
    from sft.pipeline.track_folder import track_folder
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
        raise click.UsageError("give SEQUENCE, a folder of numbered observation folders")
    summary = track_folder(sequence, out, template=template_path, settings=settings, skip_bad_frames=skip_bad_frames,
                           overwrite=overwrite, overlay=not no_overlay)
    click.echo(summary)
