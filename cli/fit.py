"""`sft fit`: estimate the cloth's shape from one observation folder."""

from __future__ import annotations

import json
from pathlib import Path

import click

__all__ = ["fit_command"]


@click.command("fit")
@click.argument("obs_dir", required=False, type=click.Path(path_type=Path))
@click.option("--example", default=None, help="Fit a bundled example observation instead of OBS_DIR (e.g. 'towel').")
@click.option("--template", "template_path", default=None, type=click.Path(path_type=Path), help="Template mesh (OBJ/PLY with UVs); default: the 4 x 6 grid.")
@click.option("--method", default="hybrid", show_default=True, help="Method name (see `sft fit --list-methods`).")
@click.option("--out", default=Path("sft-fit"), show_default=True, type=click.Path(path_type=Path), help="Output folder.")
@click.option("--overwrite", is_flag=True, help="Replace results already in OUT.")
@click.option("--list-methods", is_flag=True, help="List the available methods and exit.")
def fit_command(obs_dir, example, template_path, method, out, overwrite, list_methods) -> None:
    """Fit the template to the observation in OBS_DIR and write mesh.obj, result.json and comparison.png.

    \b
    Examples:
      sft fit --example towel --out fit-out
      sft fit obs/ --template towel.obj --method template --out fit-out
    """
    import sft
    from sft.fitting import fit_folder

    if list_methods:
        for name, desc in sft.available_methods().items():
            click.echo(f"{name:12s} {desc}")
        return
    if (obs_dir is None) == (example is None):
        raise click.UsageError("give either OBS_DIR or --example NAME")
    folder = sft.example_path(example) if example else obs_dir
    summary = fit_folder(folder, out, template=template_path, method=method, overwrite=overwrite)
    # The results are written either way (the comparison shows what went wrong); a method that
    # could not produce an estimate must still fail the command, so scripts notice.
    if json.loads((Path(out) / "result.json").read_text()).get("success") is False:
        raise click.ClickException(summary)
    click.echo(summary)
