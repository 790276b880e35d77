"""`sft fit`: estimate the cloth's shape from one observation folder, or from a camera's files."""

from __future__ import annotations

import json
from pathlib import Path

import click

from sft_cli._settings import method_settings_from_cli, settings_options

__all__ = ["fit_command"]

_PATH = click.Path(path_type=Path)


def _raw_files(folder: Path) -> tuple[Path, Path, Path] | None:
    """(rgb, depth, intrinsics) when ``folder`` holds a camera's files rather than an observation
    (no camera pose: Open3D ``intrinsics.json``, or a ``camera.json`` without ``world_to_camera``)."""
    cam = folder / "camera.json"
    if cam.is_file():
        try:
            if "world_to_camera" in json.loads(cam.read_text()):
                return None
        except (json.JSONDecodeError, UnicodeDecodeError):
            return None  # Observation.load reports it
    elif (folder / "intrinsics.json").is_file():
        cam = folder / "intrinsics.json"
    else:
        return None
    depth = folder / "depth.png" if (folder / "depth.png").is_file() else folder / "depth.npy"
    return folder / "rgb.png", depth, cam


@click.command("fit")
@click.argument("obs_dir", required=False, type=_PATH)
@click.option("--example", default=None, help="Fit a bundled example instead of OBS_DIR ('towel', or 'towel-sensor': raw camera files).")
@click.option("--rgb", default=None, type=_PATH, help="Colour image of a camera (with --depth and --intrinsics).")
@click.option("--depth", default=None, type=_PATH, help="Depth image: 16-bit PNG (value = metres x --depth-scale) or float .npy in metres.")
@click.option("--intrinsics", default=None, type=_PATH, help="Colour camera intrinsics: camera.json or Open3D PinholeCameraIntrinsic JSON.")
@click.option("--depth-scale", default=1000.0, show_default=True, help="Depth PNG units per metre (1000: millimetres).")
@click.option("--depth-intrinsics", default=None, type=_PATH, help="Depth camera intrinsics, to register depth to colour.")
@click.option("--depth-to-color", default=None, type=_PATH, help="4 x 4 depth-to-colour extrinsics JSON (metres), with --depth-intrinsics.")
@click.option("--scale", "metres_per_unit", default=None, type=float, help="Metres per template unit (default 1: a metric template).")
@click.option("--fit-scale", is_flag=True, help="Estimate the template's scale from the cloth's visible area.")
@click.option("--no-clean", is_flag=True, help="Skip depth cleaning (flying pixels, holes, bilateral smoothing).")
@click.option("--no-align", is_flag=True, help="Trust the depth-to-colour registration as given (no check against the cloth).")
@click.option("--no-focal-check", is_flag=True, help="Trust the focal length as given (no check against the texture's distances).")
@click.option("--template", "template_path", default=None, type=_PATH, help="Template mesh (OBJ/PLY with UVs); default: the 4 x 6 grid.")
@click.option("--method", default="hybrid", show_default=True, help="Method name (see `sft fit --list-methods`).")
@click.option("--out", default=Path("sft-fit"), show_default=True, type=_PATH, help="Output folder.")
@click.option("--overwrite", is_flag=True, help="Replace results already in OUT.")
@click.option("--list-methods", is_flag=True, help="List the available methods and exit.")
@click.option("--show-settings", is_flag=True, help="Print the method's settings (after --settings and --set) as JSON and exit.")
@settings_options
def fit_command(obs_dir, example, rgb, depth, intrinsics, depth_scale, depth_intrinsics, depth_to_color, metres_per_unit,
                fit_scale, no_clean, no_align, no_focal_check, template_path, method, out, overwrite, list_methods,
                show_settings, assignments, settings_file) -> None:
    """Fit the template to an observation and write mesh.obj, result.json and comparison.png.

    OBS_DIR is an observation folder (rgb.png, depth.png, camera.json with the pose, mask.png), or a
    camera's raw files (rgb.png, depth.png and intrinsics.json, or a camera.json without a pose):
    those are cleaned and segmented first (table plane, cloth mask, world frame from the table).

    \b
    Examples:
      sft fit --example towel --out fit-out
      sft fit --rgb color.png --depth depth.png --intrinsics intrinsics.json --fit-scale --out fit-out
      sft fit obs/ --template towel.obj --method template --out fit-out
      sft fit obs/ --set refine.iterations=300 --set starts=all --out fit-out
      sft fit obs/ --settings fit-out/result.json --out fit-again
      sft fit --method hybrid --show-settings
    """
    import sft
    from sft.pipeline.folder import fit_folder, fit_rgbd

    if list_methods:
        for name, desc in sft.available_methods().items():
            click.echo(f"{name:12s} {desc}")
        return
    settings = method_settings_from_cli(method, settings_file, assignments)
    if show_settings:
        click.echo(settings.to_json())
        return
    files = [rgb, depth, intrinsics]
    if any(f is not None for f in files):
        if obs_dir is not None or example is not None:
            raise click.UsageError("give OBS_DIR, --example or --rgb/--depth/--intrinsics, not several")
        if any(f is None for f in files):
            raise click.UsageError("--rgb, --depth and --intrinsics go together")
    elif (obs_dir is None) == (example is None):
        raise click.UsageError("give OBS_DIR, --example NAME, or --rgb/--depth/--intrinsics")
    else:
        folder = sft.example_path(example) if example else obs_dir
        raw = _raw_files(Path(folder))
        if raw is not None:
            files = list(raw)
    if all(f is not None for f in files):
        summary = fit_rgbd(*files, out, template=template_path, method=method, overwrite=overwrite, depth_scale=depth_scale,
                           depth_intrinsics=depth_intrinsics, depth_to_color=depth_to_color, metres_per_unit=metres_per_unit,
                           fit_scale=fit_scale, clean=not no_clean, align=not no_align,
                           calibrate_focal=not no_focal_check, settings=settings)
    else:
        summary = fit_folder(folder, out, template=template_path, method=method, overwrite=overwrite, settings=settings)
    # The results are written either way (the comparison shows what went wrong); a method that
    # could not produce an estimate must still fail the command, so scripts notice.
    if json.loads((Path(out) / "result.json").read_text()).get("success") is False:
        raise click.ClickException(summary)
    click.echo(summary)
