"""Small observations shipped with the package, for the README, tests and a first `sft fit`."""

from __future__ import annotations

from sft.errors import InputError

from pathlib import Path

__all__ = ["EXAMPLES", "example_path"]

EXAMPLES = ("towel", "towel-sensor")


def example_path(name: str = "towel") -> Path:
    """Folder of a bundled example: ``towel`` is an observation folder (with ``gt_mesh.obj``, the
    true shape); ``towel-sensor`` a camera's raw files (``truth.json`` holds the truth)."""
    if name not in EXAMPLES:
        raise InputError(f"unknown example {name!r}; available: {', '.join(EXAMPLES)}")
    return Path(__file__).resolve().parent / name
