"""`sft fit`: estimate the cloth's shape from observation folders, or from a camera's files."""

from __future__ import annotations

import json
from pathlib import Path

import click

from sft_cli._settings import apply_threads, method_settings_from_cli, settings_options, threads_option

__all__ = ["fit_command"]

_PATH = click.Path(path_type=Path)


@click.command("fit")
@click.argument("obs_dirs", nargs=-1, type=_PATH, metavar="[OBS_DIR]...")
@click.option("--example", default=None, help="Fit a bundled example instead of OBS_DIR (see --list-examples).")
@click.option("--rgb", default=None, type=_PATH, help="Colour image of a camera (with --depth and --intrinsics); "
              "leave it out to fit depth alone, without colour terms.")
@click.option("--depth", default=None, type=_PATH, help="Depth image: 16-bit PNG (value = metres x --depth-scale) or float .npy in metres.")
@click.option("--intrinsics", default=None, type=_PATH, help="Colour camera intrinsics: camera.json or Open3D PinholeCameraIntrinsic JSON.")
@click.option("--depth-scale", default=1000.0, show_default=True, help="Depth PNG units per metre (1000: millimetres).")
@click.option("--depth-intrinsics", default=None, type=_PATH, help="Depth camera intrinsics, to register depth to colour.")
@click.option("--depth-to-color", default=None, type=_PATH, help="4 x 4 depth-to-colour extrinsics JSON (metres), with --depth-intrinsics.")
@click.option("--scale", "metres_per_unit", default=None, type=float, help="Metres per template unit (default 1: a metric template).")
@click.option("--fit-scale", is_flag=True, help="Estimate the template's scale from the cloth's visible area.")
@click.option("--no-clean", is_flag=True, help="Skip depth cleaning (flying pixels, holes, bilateral smoothing) of a camera's "
              "frame (raw files, or an OBS_DIR without mask.png whose depth runs to the image's edges).")
@click.option("--no-align", is_flag=True, help="Trust the depth-to-colour registration as given (no check against the cloth).")
@click.option("--no-focal-check", is_flag=True, help="Trust the focal length as given (no check against the texture's distances).")
@click.option("--mask-from-depth", is_flag=True, help="An OBS_DIR without mask.png: take every pixel of valid depth as "
              "cloth (default: find the cloth on the table plane when the depth holds one).")
@click.option("--template", "template_path", default=None, type=_PATH, help="Template mesh (OBJ/PLY with UVs); default: the 4 x 6 grid.")
@click.option("--method", default="hybrid", show_default=True, help="Method name (see `sft fit --list-methods`).")
@click.option("--out", default=Path("sft-fit"), show_default=True, type=_PATH, help="Output folder.")
@click.option("--overwrite", is_flag=True, help="Replace results already in OUT (in a batch: fit every frame again).")
@click.option("--workers", default=1, show_default=True, type=int, help="Batch fits: processes, one torch thread each.")
@threads_option
@click.option("--list-methods", is_flag=True, help="List the available methods and exit.")
@click.option("--list-examples", is_flag=True, help="List the bundled examples and exit.")
@click.option("--show-settings", is_flag=True, help="Print the method's settings (after --settings and --set) as JSON and exit.")
@settings_options
def fit_command(obs_dirs, example, rgb, depth, intrinsics, depth_scale, depth_intrinsics, depth_to_color, metres_per_unit,
                fit_scale, no_clean, no_align, no_focal_check, mask_from_depth, template_path, method, out, overwrite, workers, list_methods,
                list_examples, show_settings, threads, speed, device, assignments, settings_file) -> None:
    """Fit the template to an observation and write mesh.obj, result.json and comparison.png.

    OBS_DIR is an observation folder (rgb.png, depth.png, camera.json with the pose, mask.png; without
    mask.png the cloth is found on the table plane when the depth holds one), or a camera's raw files (rgb.png, depth.png and intrinsics.json, or a camera.json without a pose):
    those are cleaned and segmented first (table plane, cloth mask, world frame from the table).
    Without rgb.png (or --rgb) the fit is depth-only: every method but convex-sft runs without its
    colour terms, and result.json says so.

    Several OBS_DIRs, or one folder of them, are a batch: each frame is fitted into OUT/<its name>/
    (frames already fitted are skipped unless --overwrite), a frame that fails is recorded with its
    reason while the others go on, and OUT/summary.csv and OUT/summary.json list them all. The exit
    code is 1 when any frame failed.

    \b
    Examples:
      sft fit --example towel --out fit-out
      sft fit --rgb color.png --depth depth.png --intrinsics intrinsics.json --fit-scale --out fit-out
      sft fit --depth depth.png --intrinsics intrinsics.json --fit-scale --method arap-icp --out fit-out
      sft fit obs/ --template towel.obj --method template --out fit-out
      sft fit obs/ --speed fast --out fit-out
      sft fit obs/ --device cuda --out fit-out
      sft fit obs/ --set refine.iterations=300 --set starts=all --out fit-out
      sft fit obs/ --settings fit-out/result.json --out fit-again
      sft fit --method hybrid --show-settings
      sft fit frames/* --out fits --workers 2
      sft fit obs/ --threads 1 --out fit-out
    """
    import sft
    from sft.pipeline.batch import fit_inputs, raw_camera_files
    from sft.pipeline.folder import fit_folder, fit_rgbd

    if list_methods:
        for name, desc in sft.available_methods().items():
            click.echo(f"{name:12s} {desc}")
        return
    if list_examples:
        from sft.examples import EXAMPLES

        for name, desc in EXAMPLES.items():
            click.echo(f"{name:13s} {desc}")
        return
    settings = method_settings_from_cli(method, settings_file, assignments, speed, device)
    apply_threads(threads)
    if show_settings:
        click.echo(settings.to_json())
        return
    files = [rgb, depth, intrinsics]
    if any(f is not None for f in files):
        if obs_dirs or example is not None:
            raise click.UsageError("give OBS_DIR, --example or --rgb/--depth/--intrinsics, not several")
        if depth is None or intrinsics is None:
            raise click.UsageError("--depth and --intrinsics go together (with --rgb, or without it for a depth-only fit)")
    elif bool(obs_dirs) == (example is not None):
        raise click.UsageError("give OBS_DIR, --example NAME, or --rgb/--depth/--intrinsics")
    else:
        if obs_dirs and not (len(obs_dirs) == 1 and fit_inputs(obs_dirs) == [Path(obs_dirs[0])]):
            camera = dict(depth_scale=depth_scale, depth_intrinsics=depth_intrinsics, depth_to_color=depth_to_color,
                          metres_per_unit=metres_per_unit, fit_scale=fit_scale, clean=not no_clean, align=not no_align,
                          calibrate_focal=not no_focal_check)
            _batch(obs_dirs, out, template_path, method, settings, workers, overwrite, camera, mask_from_depth)
            return
        folder = sft.example_path(example) if example else obs_dirs[0]
        raw = raw_camera_files(Path(folder))
        if raw is not None:
            files = list(raw)
    if files[1] is not None and files[2] is not None:  # a camera's files; the colour image may be missing
        summary = fit_rgbd(*files, out, template=template_path, method=method, overwrite=overwrite, depth_scale=depth_scale,
                           depth_intrinsics=depth_intrinsics, depth_to_color=depth_to_color, metres_per_unit=metres_per_unit,
                           fit_scale=fit_scale, clean=not no_clean, align=not no_align,
                           calibrate_focal=not no_focal_check, settings=settings)
    else:
        summary = fit_folder(folder, out, template=template_path, method=method, overwrite=overwrite, settings=settings,
                             mask_from_depth=mask_from_depth, clean=not no_clean)
    # The results are written either way (the comparison shows what went wrong); a method that
    # could not produce an estimate must still fail the command, so scripts notice.
    if json.loads((Path(out) / "result.json").read_text()).get("success") is False:
        raise click.ClickException(summary)
    click.echo(summary)


def _batch(obs_dirs, out, template_path, method, settings, workers, overwrite, camera, mask_from_depth) -> None:
    from sft.pipeline.batch import fit_batch

    summary = fit_batch(obs_dirs, out, template=template_path, method=method, settings=settings, workers=workers,
                        overwrite=overwrite, camera_options=camera, mask_from_depth=mask_from_depth)
    frames = summary["frames"]
    counts = ", ".join(f"{n} {status}" for status, n in sorted(summary["counts"].items()))
    for row in frames:
        if not row.get("success"):
            click.echo(f"{row['frame']}: {row['status']}: {row.get('message')}", err=True)
    line = f"{len(frames)} frames ({counts}; {summary['fitted_this_run']} fitted now); wrote {Path(out) / 'summary.csv'}"
    if summary["failed"]:
        raise click.ClickException(line)
    click.echo(line)
