"""Small observations shipped with the package, for the README, tests and a first `sft fit`."""

from __future__ import annotations

from pathlib import Path

from sft.errors import InputError

__all__ = ["EXAMPLES", "example_path"]

# name: what it is (`sft fit --list-examples`). Regenerate them with `python -m sft.examples._make`.
EXAMPLES = {
    "towel": "a typical fit: the 4 x 6 textured cloth after one grasp, an exact render (a `paper` test sample "
             "whose `hybrid` error is near that protocol's median); gt_mesh.obj holds the truth",
    "towel-fold": "a hard case: the same cloth with its far end rolled over onto itself, part of it hidden under the "
                  "curl; gt_mesh.obj holds the truth",
    "towel-plain": "a plain (textureless) cloth, an exact render (a `plain` test sample): nothing tells its "
                   "symmetric poses apart; gt_mesh.obj holds the truth",
    "towel-sensor": "a camera's raw files: the rolled towel as a 0.4 x 0.6 m cloth through the simulated depth sensor "
                    "(noise, holes, a table and a box in view, no pose, no mask); fit with --fit-scale; "
                    "truth.json holds the truth",
}


def example_path(name: str = "towel") -> Path:
    """Folder of a bundled example (:data:`EXAMPLES` says what each one is).

    Raises:
        InputError: an unknown name (the message lists the examples).
    """
    if name not in EXAMPLES:
        raise InputError(f"unknown example {name!r}; available: {', '.join(EXAMPLES)}")
    return Path(__file__).resolve().parent / name
