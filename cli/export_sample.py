"""`sft export-sample`: one generated sample as an observation folder plus its true mesh, or a
sample's sequence as numbered frame folders for `sft track`."""

from __future__ import annotations

from pathlib import Path

import click

__all__ = ["export_sample_command"]


@click.command("export-sample")
@click.argument("split_dir", type=click.Path(path_type=Path))
@click.argument("index", type=int)
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--sequence", is_flag=True, help="Write the sample's frames (a split made with --sequence) as "
              "OUT/frame_0000/, ... for `sft track`.")
@click.option("--sensor", is_flag=True, help="With --sequence: write each frame as a depth camera gives it (rgb.png, "
              "16-bit depth.png, intrinsics.json; a table and a box in view, sensor noise), with truth.json.")
@click.option("--width", default=640, show_default=True, help="With --sensor: image width, pixels.")
@click.option("--height", default=480, show_default=True, help="With --sensor: image height, pixels.")
@click.option("--scale", "metres_per_unit", default=0.1, show_default=True,
              help="With --sensor: metres per template unit (0.1: the 4 x 6 cloth is 0.4 x 0.6 m).")
@click.option("--no-noise", is_flag=True, help="With --sensor: exact depth (to the millimetre) and colour.")
@click.option("--overwrite", is_flag=True, help="Replace an observation already in OUT.")
def export_sample_command(split_dir: Path, index: int, out: Path, sequence: bool, sensor: bool, width: int, height: int,
                          metres_per_unit: float, no_noise: bool, overwrite: bool) -> None:
    """Write sample INDEX of SPLIT_DIR (e.g. data/test) to OUT, ready for `sft fit OUT`; with
    --sequence, its frames, ready for `sft track OUT`.

    \b
    Examples:
      sft export-sample data/test 0 sample0 && sft fit sample0 --out fit0
      sft export-sample seq/test 0 seq0 --sequence && sft track seq0 --out track0
      sft export-sample seq/test 0 cam0 --sequence --sensor && sft track cam0 --scale 0.1 --out track-cam0
    """
    from sft.data import export_sample, export_sequence
    from sft.data.sensor import SensorProtocol

    if sensor and not sequence:
        raise click.UsageError("--sensor goes with --sequence (one frame through the sensor: `sft bench --protocol sensor`)")
    if sequence:
        cfg = SensorProtocol(width=width, height=height, metres_per_unit=metres_per_unit, noise=not no_noise) if sensor else None
        export_sequence(split_dir, index, out, sensor=cfg, overwrite=overwrite)
    else:
        export_sample(split_dir, index, out, overwrite=overwrite)
    click.echo(f"wrote {out}")
