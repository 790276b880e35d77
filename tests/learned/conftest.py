from __future__ import annotations

import pytest

import sft
from sft.data import generate_split


@pytest.fixture(scope="session")
def tiny_split(tmp_path_factory):
    """Six simulated training pairs of a 1 x 1.4 cloth (6 x 8 vertices) at 32 x 32 pixels."""
    template = sft.Template.grid(1.0, 1.4, 6, 8, texture_px_per_unit=32)
    out = tmp_path_factory.mktemp("learned-data")
    generate_split(out, split="train", template=template, workers=1, seed=3, count=6, image_size=(32, 32), progress=False)
    return out / "train"
