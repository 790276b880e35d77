"""`sft export-sample`: one generated sample as an observation folder plus its true mesh."""

from __future__ import annotations

from pathlib import Path

import click

__all__ = ["export_sample_command"]


@click.command("export-sample")
@click.argument("split_dir", type=click.Path(path_type=Path))
@click.argument("index", type=int)
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--overwrite", is_flag=True, help="Replace an observation already in OUT.")
def export_sample_command(split_dir: Path, index: int, out: Path, overwrite: bool) -> None:
    """Write sample INDEX of SPLIT_DIR (e.g. data/test) to OUT, ready for `sft fit OUT`.

    \b
    Example:
      sft export-sample data/test 0 sample0 && sft fit sample0 --out fit0
    """
    from sft.data import export_sample

    export_sample(split_dir, index, out, overwrite=overwrite)
    click.echo(f"wrote {out}")
