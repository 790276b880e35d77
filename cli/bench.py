"""`sft bench`: compare methods on the same held-out samples."""

from __future__ import annotations

import shlex
import sys
from pathlib import Path

import click

from sft_cli._settings import bench_settings_from_cli, settings_options

__all__ = ["bench_command"]


@click.command("bench")
@click.option("--data", "data_root", default=None, type=click.Path(path_type=Path),
              help="Dataset root holding split folders (with --protocol: where its data is kept, made if missing).")
@click.option("--split", default="test", show_default=True, help="Split folder under --data.")
@click.option("--protocol", default=None,
              help="Named setting: paper | folds | plain | square | crumple | crumple-plain | aspect (makes its data if missing).")
@click.option("--methods", default="template,rigid-icp", show_default=True, help="Comma-separated method names.")
@click.option("--limit", default=None, type=int, help="Only the first N samples.")
@click.option("--workers", default=1, show_default=True, type=int, help="Processes.")
@click.option("--no-hausdorff", is_flag=True, help="Skip the (slowest) Hausdorff metric.")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Results folder (resumes when re-run).")
@click.option("--report", default=None, type=click.Path(path_type=Path), help="Markdown report path (default OUT/report.md).")
@settings_options
def bench_command(data_root, split, protocol, methods, limit, workers, no_hausdorff, out, report, speed, device,
                  assignments, settings_file) -> None:
    """Run METHODS on the same samples and write samples.jsonl, results.json/.csv, report.md and figures.

    \b
    Examples:
      sft bench --protocol paper --methods template,rigid-icp --limit 100 --out bench-paper
      sft bench --data data --split test --methods template --out bench-mine
      sft bench --protocol folds --methods hybrid,optimize --set refine.iterations=300 --out bench-300
      sft bench --protocol paper --methods hybrid,arap-icp --set hybrid:starts=all --out bench-all
      sft bench --protocol paper --methods hybrid,rigid-icp --speed fast --out bench-fast
      sft bench --protocol paper --methods hybrid,rigid-icp --device cuda --out bench-gpu

    --set KEY=VALUE changes a setting of every method; --set METHOD:KEY=VALUE of one. --settings
    FILE is a JSON object {method: settings}.
    """
    from sft.eval.bench import run_bench
    from sft.eval.protocols import get_protocol, protocol_data

    if protocol is None and data_root is None:
        raise click.UsageError("give --data DIR or --protocol NAME")
    names = [m.strip() for m in methods.split(",") if m.strip()]
    settings = bench_settings_from_cli(names, settings_file, assignments, speed, device)  # checked before any data is made
    proto = None
    if protocol is not None:
        proto = get_protocol(protocol)
        limit = proto.count if limit is None else limit
        folder = protocol_data(proto, data_root, limit=limit, workers=None)
    else:
        folder = data_root / split
    summary = run_bench(folder, methods=names, out=out, limit=limit, workers=workers, settings=settings,
                        protocol=None if proto is None else proto.to_dict(), hausdorff=not no_hausdorff,
                        report=report, command="sft " + " ".join(shlex.quote(a) for a in sys.argv[1:]),
                        speed=speed)
    headline = summary.get("headline", "mean_vertex_error")
    label = headline.replace("_", " ").replace("symmetric vertex error", "symmetric error")
    for name in names:
        s = summary["methods"][name]
        err = s["metrics"].get(headline)
        text = f"{err['mean']:.4f} +- {err['std']:.4f}" if err else "n/a"
        ratio = s.get("ratio_to_exact")
        exact = f", {ratio['ratio']:.2f} x its exact-observation error {ratio['exact']:.4f}" if ratio else ""
        click.echo(f"{name:12s} {label} {text}{exact}  ({s['succeeded']}/{s['samples']} ok, {s['seconds_per_sample']:.3f} s/sample)")
    click.echo(f"wrote {out / 'report.md'}")
