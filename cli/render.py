"""`sft render`: the exact renderer from the command line."""

from __future__ import annotations

from pathlib import Path

import click

__all__ = ["render_command"]


@click.command("render")
@click.argument("mesh", type=click.Path(path_type=Path))
@click.option("--camera", "camera_path", required=True, type=click.Path(path_type=Path), help="Camera JSON (ours or Open3D's).")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Observation folder to write.")
@click.option("--depth-format", type=click.Choice(["png", "npy"]), default="png", show_default=True)
@click.option("--depth-scale", type=float, default=None, help="depth.png scale (default: the camera JSON's, else 1000).")
@click.option("--overwrite", is_flag=True, help="Replace an observation already in OUT.")
def render_command(mesh: Path, camera_path: Path, out: Path, depth_format: str, depth_scale: float | None, overwrite: bool) -> None:
    """Render MESH (OBJ/PLY with UVs) exactly into an observation folder.

    \b
    Example:
      sft render cloth.obj --camera camera.json --out obs/
    """
    from sft.render.observe import render_observation

    render_observation(mesh, camera_path, out, depth_format=depth_format, depth_scale=depth_scale, overwrite=overwrite)
    click.echo(f"wrote {out}")
