"""`sft view`: the 3D view of a fit (view.html), written when missing, optionally opened."""

from __future__ import annotations

from pathlib import Path

import click

__all__ = ["view_command"]


@click.command("view")
@click.argument("fit_dir", type=click.Path(path_type=Path))
@click.option("--open", "open_browser", is_flag=True, help="Open the page in the default web browser.")
def view_command(fit_dir: Path, open_browser: bool) -> None:
    """Print the path of FIT_DIR's view.html, an offline interactive 3D view of the fit.

    FIT_DIR is a folder written by `sft fit`. When it has no view.html yet, the page (and
    mesh.png, the mesh from three viewpoints) is made from its mesh.obj and the observation fitted.

    \b
    Examples:
      sft view fit-out
      sft view fit-out --open
    """
    import webbrowser

    from sft.pipeline.view import view_fit

    page = view_fit(fit_dir)
    click.echo(str(page))
    if open_browser and not webbrowser.open(page.resolve().as_uri()):
        click.echo("Could not open a web browser; open the path above.", err=True)
