"""`sft generate`: make (or resume) a split of simulated training/benchmark data."""

from __future__ import annotations

import json
from pathlib import Path

import click

__all__ = ["generate_command"]


@click.command("generate")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Dataset root; the split goes to OUT/<split>.")
@click.option("--split", type=click.Choice(["train", "val", "test"]), default="train", show_default=True)
@click.option("--count", required=True, type=int, help="Samples in the split.")
@click.option("--preset", default="paper", show_default=True, help="Simulator preset: paper | folds.")
@click.option("--texture", default="textured", show_default=True, help="Cloth texture: textured | plain.")
@click.option("--seed", default=0, show_default=True, type=int)
@click.option("--workers", default=None, type=int, help="Processes (default: all cores).")
@click.option("--shard", default=None, help="K/N: make only the K-th of N contiguous parts (0-based).")
@click.option("--image-size", default=128, show_default=True, type=int, help="Square image size in pixels.")
@click.option("--template", "template_path", default=None, type=click.Path(path_type=Path), help="Grid template mesh (default: 4 x 6).")
@click.option("--overwrite", is_flag=True, help="Replace a dataset made with other settings.")
def generate_command(out, split, count, preset, texture, seed, workers, shard, image_size, template_path, overwrite) -> None:
    """Simulate, render and store COUNT samples; re-running the same command resumes.

    \b
    Examples:
      sft generate --out data --split train --count 10000 --workers 2
      sft generate --out data --split test --count 1000 --seed 0
      sft generate --out data --split train --count 10000 --shard 3/8   # one of 8 machines
    """
    from sft.data import generate_split, parse_shard
    from sft.template import Template

    template = Template.load(template_path) if template_path else None
    meta = generate_split(
        out, split=split, count=count, preset=preset, texture=texture, seed=seed, workers=workers,
        shard=parse_shard(shard), image_size=(image_size, image_size), template=template, overwrite=overwrite,
    )
    click.echo(json.dumps({"split": split, "quality": meta["quality"]}, indent=2))
