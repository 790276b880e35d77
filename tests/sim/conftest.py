from __future__ import annotations

import pytest

import sft


@pytest.fixture(scope="module")
def tiny_template() -> sft.Template:
    """A 1 x 1.4 cloth with 6 x 8 vertices: the report's cloth scaled by 1/4, cheap to simulate."""
    return sft.Template.grid(1.0, 1.4, 6, 8, texture_px_per_unit=8)


@pytest.fixture(scope="module")
def uneven_template() -> sft.Template:
    """5 x 8 vertices on 1 x 1.4: spacing 0.25 along x, 0.2 along y."""
    return sft.Template.grid(1.0, 1.4, 5, 8, texture_px_per_unit=8)
