"""`sft train`: train DeformNet on a split made by `sft generate`."""

from __future__ import annotations

import os
from pathlib import Path

import click

__all__ = ["train_command"]


@click.command("train")
@click.option("--data", multiple=True, type=click.Path(path_type=Path),
              help="Training split folder (e.g. data/train); repeat to mix splits (same template and image size).")
@click.option("--sensor-data", multiple=True, type=click.Path(path_type=Path),
              help="A split made with `sft generate --sensor`: its samples as the simulated depth camera saw them "
                   "(prepared as `sft fit` prepares a camera's files) are training pairs too; give the same split as "
                   "--data as well for a mix of exact and sensor pairs.")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Output folder: last.pt, best.pt, history.json, loss_curve.png.")
@click.option("--epochs", default=10, show_default=True)
@click.option("--encoder", default="small", show_default=True, help="small | resnet18 | resnet18-half.")
@click.option("--modalities", default="rgb,depth,normals", show_default=True, help="Comma-separated subset of rgb,depth,normals.")
@click.option("--batch-size", default=32, show_default=True)
@click.option("--lr", default=1e-3, show_default=True)
@click.option("--loss", "loss_preset", default="default", show_default=True,
              help="default (1, 0.3, 1000, 0) | paper (1, 0.3, 1000, 100) | isometry1 (1, 0.3, 1000, 1) | displacement.")
@click.option("--no-fourier", is_flag=True, help="Drop the UV Fourier features (ablation).")
@click.option("--val", "val_data", default=None, type=click.Path(path_type=Path), help="Validation split (default: hold out 5% of each --data).")
@click.option("--max-samples", default=None, type=int, help="Use only the first N training pairs of each split.")
@click.option("--device", default="cpu", show_default=True)
@click.option("--bf16", is_flag=True, help="bfloat16 autocast (faster on CPUs with AMX and on GPUs).")
@click.option("--channels-last", is_flag=True)
@click.option("--threads", default=None, type=int, help="torch threads (default: leave torch's choice).")
@click.option("--seed", default=0, show_default=True)
@click.option("--depth-normals", default=0.0, show_default=True, type=float,
              help="Share of training pairs whose normals input is computed from their depth (what a camera gives) "
                   "instead of the renderer's exact face normals; the validation then also reports that error.")
@click.option("--init", "init", default=None, type=click.Path(path_type=Path), help="Start from this checkpoint's weights (fine-tune).")
@click.option("--model", "model_kind", default="deformnet", show_default=True, type=click.Choice(["deformnet", "dense"]),
              help="deformnet: DeformNet (the family model on family splits); dense: the dense-correspondence network "
                   "(any grid cloth's splits).")
@click.option("--widths", default=None,
              help="--model dense, a new run: the network's channels at its four scales, comma-separated "
                   "(default 32,48,64,96; a resumed or --init run keeps its checkpoint's).")
def train_command(data, sensor_data, out, epochs, encoder, modalities, batch_size, lr, loss_preset, no_fourier, val_data, max_samples,
                  device, bf16, channels_last, threads, seed, depth_normals, init, model_kind, widths) -> None:
    """Train DeformNet; re-running the same command resumes from OUT/last.pt.

    Splits made with `sft generate --family` train the family model (one network for every grid
    cloth; `--batch-size`, `--lr`, `--epochs`, `--val`, `--max-samples`, `--seed`, `--threads` and
    `--init` apply to it); `--init` with a family checkpoint fine-tunes it on any grid cloth's split.
    `--model dense` trains the dense-correspondence network (the same options apply to it).

    \b
    Examples:
      sft train --data data/train --out runs/small --epochs 10
      sft train --data family/train --val family/val --out runs/family --epochs 15 --batch-size 16
      sft train --model dense --data family/train --val family/val --out runs/dense --batch-size 16
      sft train --model dense --widths 48,72,96,144 --data family/train --out runs/dense-wide
      sft train --data mytowel/train --init sft/learned/weights/deformnet-family.pt --out runs/mytowel
      sft train --data paper/train --data folds/train --out runs/mixed --init runs/small/best.pt
      sft train --data sensor/train --sensor-data sensor/train --out runs/sensor-mix --init runs/small/best.pt
      torchrun --nproc_per_node 2 -m sft_cli.main train --data data/train --out runs/ddp
    """
    import torch

    from sft.learned.losses import DEFAULT_DEFORM_WEIGHTS, DISPLACEMENT_ONLY, ISOMETRY_1, PAPER_DEFORM_WEIGHTS
    from sft.training.train import TrainConfig, train_deformnet

    from sft.data import load_split

    from sft.learned.predict import is_family_checkpoint

    if not data and not sensor_data:
        raise click.UsageError("give --data or --sensor-data (or both)")
    net = None
    if widths is not None:
        if model_kind != "dense":
            raise click.UsageError("--widths applies to --model dense only")
        from sft.learned.dense import DenseNetConfig

        try:
            channels = tuple(int(w) for w in widths.split(","))
        except ValueError:
            raise click.BadParameter(f"expected four comma-separated integers, got {widths!r}", param_hint="--widths") from None
        net = DenseNetConfig(widths=channels)  # a bad count or size raises InputError (exit code 2)
    if threads:  # both trainers below run with them
        torch.set_num_threads(threads)
    first = load_split((data or sensor_data)[0], allow_incomplete=True)
    data = list(data) + [load_split(p, allow_incomplete=True).sensor_split() for p in sensor_data]
    if model_kind == "dense":
        from sft.training.dense import DenseTrainConfig, train_dense

        config = DenseTrainConfig(epochs=epochs, batch_size=batch_size, lr=lr, max_samples=max_samples, seed=seed)
        result = train_dense(list(data), out, config, net=net, val_data=[val_data] if val_data else [], init=init)
        click.echo(f"best validation position error {result['best_val_error']:.4f} shorter sides; checkpoints in {out}")
        return
    if first.is_family or (init is not None and is_family_checkpoint(Path(init))):
        from sft.training.family import FamilyTrainConfig, train_family

        config = FamilyTrainConfig(epochs=epochs, batch_size=batch_size, lr=lr, max_samples=max_samples, seed=seed)
        result = train_family(list(data), out, config, val_data=val_data, init=init)
        click.echo(f"best validation symmetric vertex error {result['best_val_error']:.4f} shorter sides; checkpoints in {out}")
        return
    presets = {"default": DEFAULT_DEFORM_WEIGHTS, "paper": PAPER_DEFORM_WEIGHTS, "displacement": DISPLACEMENT_ONLY,
               "isometry1": ISOMETRY_1}
    if loss_preset not in presets:
        raise click.BadParameter(f"must be one of {sorted(presets)}", param_hint="--loss")
    # A bad value raises InputError: the group prints it as one line and exits with 2.
    config = TrainConfig(epochs=epochs, encoder=encoder, modalities=tuple(m.strip() for m in modalities.split(",")),
                         batch_size=batch_size, lr=lr, weights=presets[loss_preset], use_fourier=not no_fourier,
                         max_samples=max_samples, bf16=bf16, seed=seed, depth_normals=depth_normals)
    result = train_deformnet(list(data), out, config, val_data=val_data, init=init, device=device,
                             channels_last=channels_last)
    if int(os.environ.get("RANK", "0")) == 0:  # one line per run, not per process
        click.echo(f"best validation mean vertex error {result['best_val_vertex_error']:.4f}; checkpoints in {out}")
