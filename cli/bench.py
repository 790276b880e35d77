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
@click.option("--methods", default=None, help="Comma-separated method names (default: template,rigid-icp; on "
              "sequences track,hybrid: `track` is the tracker, the others fit every --every-th frame alone).")
@click.option("--every", default=5, show_default=True, type=int,
              help="On sequences: the single-frame methods fit frames every-1, 2 every-1, ...")
@click.option("--limit", default=None, type=int, help="Only the first N samples.")
@click.option("--workers", default=1, show_default=True, type=int, help="Processes.")
@click.option("--no-hausdorff", is_flag=True, help="Skip the (slowest) Hausdorff metric.")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Results folder (resumes when re-run).")
@click.option("--report", default=None, type=click.Path(path_type=Path), help="Markdown report path (default OUT/report.md).")
@settings_options
def bench_command(data_root, split, protocol, methods, every, limit, workers, no_hausdorff, out, report, speed, device,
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
      sft bench --protocol track-paper --methods track,hybrid --limit 10 --workers 2 --out bench-track

    --set KEY=VALUE changes a setting of every method; --set METHOD:KEY=VALUE of one. --settings
    FILE is a JSON object {method: settings}. On a split of sequences (the track-* protocols, or
    data made with `sft generate --sequence`) the tracker runs over each sequence (--set
    track:KEY=VALUE changes its settings) and the other methods fit every --every-th frame alone.
    """
    from sft.eval.bench import run_bench
    from sft.eval.protocols import get_protocol, protocol_data

    if protocol is None and data_root is None:
        raise click.UsageError("give --data DIR or --protocol NAME")
    proto = None if protocol is None else get_protocol(protocol)
    sequences = proto.sequence is not None if proto is not None else _is_sequence_split(data_root / split)
    names = [m.strip() for m in (methods or ("track,hybrid" if sequences else "template,rigid-icp")).split(",") if m.strip()]
    if sequences:
        _bench_sequences(proto, data_root, split, names, every, limit, workers, out, speed, device, assignments,
                         settings_file)
        return
    if "track" in names:
        raise click.UsageError("the method 'track' runs on sequences: give a track-* protocol or data made with "
                               "`sft generate --sequence`")
    settings = bench_settings_from_cli(names, settings_file, assignments, speed, device)  # checked before any data is made
    if protocol is not None:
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


def _is_sequence_split(folder: Path) -> bool:
    from sft.data import load_split
    from sft.errors import InputError

    try:
        return load_split(folder, allow_incomplete=True).is_sequence
    except InputError:
        return False  # run_bench says what is wrong with the folder


def _bench_sequences(proto, data_root, split, names, every, limit, workers, out, speed, device, assignments,
                     settings_file) -> None:
    from sft.errors import InputError
    from sft.eval.protocols import protocol_data
    from sft.eval.track import run_track_bench
    from sft.pipeline.track import TrackSettings
    from sft.settings import on_device

    if "track" not in names:
        raise InputError(f"on sequences --methods must include track (the tracker), got {','.join(names)}")
    single = [m for m in names if m != "track"]
    ours = tuple(a.partition(":")[2] for a in assignments if a.partition(":")[0] == "track" and "=" not in a.partition(":")[0])
    others = tuple(a for a in assignments if a.partition(":")[0] != "track" or "=" in a.partition(":")[0])
    track_settings = TrackSettings().override(list(ours)) if ours else TrackSettings()
    track_settings = on_device(track_settings, device, name="--device")
    single_settings = bench_settings_from_cli(single, settings_file, others, speed, device) if single else {}
    if proto is not None:
        limit = proto.count if limit is None else limit
        folder = protocol_data(proto, data_root, limit=limit, workers=None)
    else:
        folder = data_root / split
    summary = run_track_bench(folder, out, track_settings=track_settings, single=single_settings, limit=limit,
                              every=every, workers=workers, protocol=None if proto is None else proto.to_dict(),
                              command="sft " + " ".join(shlex.quote(a) for a in sys.argv[1:]))
    t = summary["track"]
    click.echo(f"track        {summary['headline'].replace('_', ' ')} {t['error']['mean']:.4f} over {summary['frames']} frames "
               f"of {summary['sequences']} sequences; {t['ms_per_frame']['median']:.0f} ms per tracked frame (median), "
               f"{100 * t['reinitialised_share']:.1f}% re-initialised, jitter {t['jitter_ratio']['mean']:.2f}x the truth's")
    for m, s in summary["single"].items():
        click.echo(f"{m:12s} {s['error']:.4f} on {s['frames']} frames alone; track {s['track_error_same_frames']:.4f} "
                   f"there ({s['track_over_single']:.2f}x)")
    click.echo(f"wrote {Path(out) / 'report.md'}")
