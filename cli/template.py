"""`sft template`: make a template mesh, a regular grid or a user's cloth mesh made regular and flat."""

from __future__ import annotations

from pathlib import Path

import click

__all__ = ["template_group"]

_TEXTURE_HELP = "Texture: textured | plain | an image file (stretched over the UV square)."


@click.group("template")
def template_group() -> None:
    """Make a template mesh (OBJ/PLY with UVs and a texture PNG) for `sft fit --template`.

    \b
    Examples:
      sft template grid --width 4 --height 6 --spacing 0.2 --out towel.obj
      sft template from-mesh scan.ply --out towel.obj --spacing 0.01
    """


@template_group.command("grid")
@click.option("--width", required=True, type=float, help="Extent along x, a multiple of the spacing.")
@click.option("--height", required=True, type=float, help="Extent along y, a multiple of the spacing.")
@click.option("--spacing", required=True, type=float, help="Distance between neighbouring vertices.")
@click.option("--out", required=True, type=click.Path(dir_okay=False, path_type=Path), help="Output mesh: *.obj or *.ply.")
@click.option("--texture", default="textured", show_default=True, help=_TEXTURE_HELP)
@click.option("--seed", default=0, show_default=True, type=int, help="Seed of the procedural texture.")
@click.option("--overwrite", is_flag=True, help="Replace an existing OUT.")
def grid_command(width, height, spacing, out, texture, seed, overwrite) -> None:
    """Make a regular grid template on z = 0.

    The grid is WIDTH x HEIGHT, centred at the origin, with vertices SPACING apart.

    \b
    Examples:
      sft template grid --width 4 --height 6 --spacing 0.2 --out towel.obj
      sft template grid --width 0.4 --height 0.6 --spacing 0.02 --texture plain --out towel.ply
    """
    from sft.template_from_mesh import grid_template

    _check_out(out, overwrite)
    template = grid_template(width, height, spacing, texture=texture, seed=seed)
    click.echo(_summary(template.save(out), template))


@template_group.command("from-mesh")
@click.argument("mesh", type=click.Path(path_type=Path))
@click.option("--out", required=True, type=click.Path(dir_okay=False, path_type=Path), help="Output mesh: *.obj or *.ply.")
@click.option("--spacing", default=None, type=float, help="Target edge length [default: 1/20 of the shorter side].")
@click.option("--texture", default="textured", show_default=True, help=_TEXTURE_HELP)
@click.option("--seed", default=0, show_default=True, type=int, help="Seed of the procedural texture.")
@click.option("--overwrite", is_flag=True, help="Replace an existing OUT.")
def from_mesh_command(mesh, out, spacing, texture, seed, overwrite) -> None:
    """Make a template from a mesh of the cloth.

    MESH (any format pymeshlab reads; UVs are not needed) is remeshed into a regular, flat template on
    z = 0, centred at the origin. It must be one open, single-layer sheet: flat, or curved the way a cloth bends (it is then laid
    flat without stretching). The result has new planar UVs, u along the longer side.

    \b
    Examples:
      sft template from-mesh scan.ply --out towel.obj
      sft template from-mesh scan.obj --spacing 0.01 --texture photo.png --out towel.obj
    """
    from sft.template_from_mesh import template_from_mesh

    _check_out(out, overwrite)
    template = template_from_mesh(mesh, spacing=spacing, texture=texture, seed=seed)
    click.echo(_summary(template.save(out), template))


def _check_out(out: Path, overwrite: bool) -> None:
    """Refuse bad output names and, without --overwrite, any file that saving would replace."""
    from sft.errors import InputError

    if out.suffix.lower() not in (".obj", ".ply"):
        raise InputError(f"--out must end in .obj or .ply, got {out.name!r}")
    if overwrite:
        return
    # What Template.save writes: the mesh, an OBJ's material and the texture PNG.
    written = [out, out.with_name(f"{out.stem}_texture.png")]
    if out.suffix.lower() == ".obj":
        written.append(out.with_name(f"{out.name}.mtl"))
    existing = [p for p in written if p.exists()]
    if existing:
        names = ", ".join(str(p) for p in existing)
        verb = "already exists" if len(existing) == 1 else "already exist"
        raise InputError(f"{names}: {verb}; pass --overwrite to replace them")


def _summary(path: Path, template) -> str:
    width, height = template.size
    lengths = template.rest_edge_lengths
    return (
        f"{path}: {template.num_verts} vertices, {template.num_faces} faces, size {width:.4g} x {height:.4g}, "
        f"edge length mean {float(lengths.mean()):.4g} min {float(lengths.min()):.4g} max {float(lengths.max()):.4g}"
    )
