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
@click.option("--preset", default="paper", show_default=True,
              help="Simulator preset (paper | folds | crumple), or a mix such as paper:0.4,folds:0.3,crumple:0.3.")
@click.option("--texture", default="textured", show_default=True, help="Cloth texture: textured | plain | patterned.")
@click.option("--family", "family_path", default=None, is_flag=False, flag_value="default",
              help="Draw each sample's cloth from a family: --family alone for the default family (aspect 1:1-1:2.5 "
                   "without 1:1.3 and 1:2.2, sizes 0.3-4, 11-21 vertices across, textured/plain/patterned), or a "
                   "JSON file of sft.family.ClothFamily settings.")
@click.option("--cameras", type=click.Choice(["report", "varied", "top-down"]), default="report", show_default=True,
              help="Camera sampling: the report's oblique view, varied (straight down to oblique, any side, "
                   "40-70 degree fields of view), or top-down.")
@click.option("--sensor", is_flag=True, help="Also see each sample through a simulated depth camera (640 x 480 or "
              "848 x 480, 0.5-1.2 m, noise, holes, a table, sometimes a box) and store it prepared as `sft fit` prepares "
              "a camera's files (sensor_* fields).")
@click.option("--sequence", "sequence_frames", default=None, type=int, metavar="N",
              help="Also store N frames of each sample's manipulation (grasp, move, release, settle), seen by its one "
                   "camera (seq_* fields; for sft track and the track-* protocols).")
@click.option("--fps", default=10.0, show_default=True, type=float, help="Frames per second of simulated time, with --sequence.")
@click.option("--seed", default=0, show_default=True, type=int)
@click.option("--workers", default=None, type=int, help="Processes (default: all cores).")
@click.option("--shard", default=None, help="K/N: make only the K-th of N contiguous parts (0-based).")
@click.option("--image-size", default=128, show_default=True, type=int, help="Square image size in pixels.")
@click.option("--template", "template_path", default=None, type=click.Path(path_type=Path), help="Grid template mesh (default: 4 x 6).")
@click.option("--overwrite", is_flag=True, help="Replace a dataset made with other settings.")
def generate_command(out, split, count, preset, texture, family_path, cameras, sensor, sequence_frames, fps, seed, workers,
                     shard, image_size, template_path, overwrite) -> None:
    """Simulate, render and store COUNT samples; re-running the same command resumes.

    \b
    Examples:
      sft generate --out data --split train --count 10000 --workers 2
      sft generate --out data --split test --count 1000 --seed 0
      sft generate --out data --split train --count 10000 --shard 3/8   # one of 8 machines
      sft generate --out family --count 6000 --family --cameras varied --preset paper:0.4,folds:0.3,crumple:0.3
      sft generate --out sensor --split train --count 2000 --sensor
      sft generate --out seq --split test --count 50 --sequence 40 --fps 10
    """
    from sft.data import generate_split, parse_shard
    from sft.data.sensor import SensorSampling
    from sft.errors import InputError
    from sft.family import ClothFamily
    from sft.io import read_json
    from sft.render.cameras import CAMERA_SAMPLINGS
    from sft.template import Template

    template = Template.load(template_path) if template_path else None
    family = None
    if family_path == "default":
        family = ClothFamily()
    elif family_path is not None:
        family = ClothFamily.from_dict(read_json(family_path, "family settings"))
    if family is not None and template is not None:
        raise InputError("--family draws each sample's cloth; it cannot be combined with --template")
    meta = generate_split(
        out, split=split, count=count, preset=preset, texture=texture, seed=seed, workers=workers,
        shard=parse_shard(shard), image_size=(image_size, image_size), template=template, overwrite=overwrite,
        family=family, camera_sampling=CAMERA_SAMPLINGS[cameras], sensor=SensorSampling() if sensor else None,
        sequence=None if sequence_frames is None else (sequence_frames, fps),
    )
    click.echo(json.dumps({"split": split, "quality": meta["quality"]}, indent=2))
