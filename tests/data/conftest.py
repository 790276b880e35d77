"""Shared fixtures of the dataset tests."""

from __future__ import annotations

import pytest

import sft


@pytest.fixture(scope="module")
def tiny_template() -> sft.Template:
    """A 1 x 1.4 cloth of 6 x 8 vertices: a sample simulates and renders in about a second."""
    return sft.Template.grid(1.0, 1.4, 6, 8, texture_px_per_unit=32)
