"""The ``--speed``, ``--device``, ``--set KEY=VALUE`` and ``--settings FILE`` options that `sft fit` and `sft bench` share,
and ``--threads`` of `sft fit` and `sft track`."""

from __future__ import annotations

from pathlib import Path

import click

__all__ = ["settings_options", "threads_option", "apply_threads", "method_settings_from_cli", "bench_settings_from_cli"]


def settings_options(fn):
    """Add ``--speed``, ``--device``, ``--set`` (repeatable) and ``--settings`` to a command."""
    from sft.pipeline.registry import SPEEDS

    fn = click.option("--device", default=None, metavar="DEVICE",
                      help="Run the methods' torch work there: cpu, cuda, cuda:1 (hybrid, optimize: the refinement; "
                           "the classical methods run on the CPU). Default: as the settings say (cpu).")(fn)
    fn = click.option("--speed", default="default", show_default=True, type=click.Choice(SPEEDS),
                      help="Speed preset of methods that have them (hybrid: fast, default, accurate); "
                           "--set changes apply on top.")(fn)
    fn = click.option("--settings", "settings_file", default=None, type=click.Path(path_type=Path),
                      help="JSON file of settings (a result.json's \"settings\" works as it is).")(fn)
    fn = click.option("--set", "assignments", multiple=True, metavar="KEY=VALUE",
                      help="Change one setting, e.g. --set refine.iterations=300 (repeatable; values as JSON).")(fn)
    return fn


def threads_option(fn):
    """Add ``--threads N`` (torch's intra-op threads for the work done in this process)."""
    return click.option("--threads", default=None, type=click.IntRange(min=1), metavar="N",
                        help="torch threads for the fits in this process (default: torch's choice, one per core). "
                             "A fit of a few hundred vertices gains little from more than one; on a small "
                             "machine one is often the fastest.")(fn)


def apply_threads(threads: int | None) -> None:
    """Set torch's thread count when ``--threads`` was given."""
    if threads is not None:
        import torch

        torch.set_num_threads(threads)


def _read(path: Path | None) -> dict | None:
    from sft.errors import InputError
    from sft.io import read_json

    if path is None:
        return None
    data = read_json(path)
    if not isinstance(data, dict):
        raise InputError(f"{path}: expected a JSON object of settings, got {type(data).__name__}")
    return data


def method_settings_from_cli(method: str, settings_file: Path | None, assignments: tuple[str, ...],
                             speed: str = "default", device: str | None = None):
    """The method's settings object from ``--speed`` or ``--settings``, then ``--set``, then
    ``--device`` (checked before any work)."""
    from sft.pipeline.registry import method_settings
    from sft.settings import on_device

    data = _read(settings_file)
    if data is not None and "settings" in data and "method" in data:  # a result.json
        data = data["settings"]
    return on_device(method_settings(method, data, assignments, speed=speed), device, name="--device")


def bench_settings_from_cli(methods: list[str], settings_file: Path | None, assignments: tuple[str, ...],
                            speed: str = "default", device: str | None = None) -> dict:
    """``{method: settings}``. The file maps method names to their settings; ``--speed`` applies to
    the methods that have the preset (the others run their defaults); ``--set KEY=VALUE`` applies
    to every method, ``--set METHOD:KEY=VALUE`` to one; ``--device`` to every method that has a
    ``device`` setting."""
    from sft.errors import InputError
    from sft.pipeline.registry import method_settings, preset_for
    from sft.settings import on_device

    data = _read(settings_file) or {}
    unknown = sorted(set(data) - set(methods))
    if unknown:
        raise InputError(f"{settings_file}: settings for method(s) {unknown} not in --methods {','.join(methods)}")
    per_method: dict[str, list[str]] = {m: [] for m in methods}
    for text in assignments:
        target, sep, rest = text.partition(":")
        if sep and "=" not in target:
            if target not in per_method:
                raise InputError(f"--set {text}: method {target!r} is not in --methods {','.join(methods)}")
            per_method[target].append(rest)
        else:
            for m in methods:
                per_method[m].append(text)
    return {m: on_device(method_settings(m, data.get(m), per_method[m],
                                         speed=preset_for(m, speed) if m not in data else "default"), device,
                         name="--device")
            for m in methods}
