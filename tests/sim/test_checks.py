from __future__ import annotations

import numpy as np
import pytest

import sft
from sft.sim import edge_stretch, flipped_fraction, self_intersections


@pytest.fixture(scope="module")
def sheet() -> sft.Template:
    return sft.Template.grid(1.0, 1.0, 5, 5, texture_px_per_unit=8)


def test_edge_stretch(sheet):
    rest = sheet.verts.double().numpy()
    assert edge_stretch(rest, sheet) == pytest.approx(0.0, abs=1e-7)
    assert edge_stretch(rest * 1.02, sheet) == pytest.approx(0.02, rel=1e-5)
    # a cylinder bent from the sheet keeps its edges within the chord shortening
    x = rest[:, 0] + 0.5
    bent = np.stack([np.sin(x), rest[:, 1], 1.0 - np.cos(x)], 1)
    assert edge_stretch(bent, sheet) <= 0.0
    with pytest.raises(ValueError, match=r"verts must have shape \(25, 3\)"):
        edge_stretch(rest[:5], sheet)


def test_self_intersections_and_flips(sheet):
    rest = sheet.verts.double().numpy()
    faces = sheet.faces.numpy()
    assert self_intersections(rest, faces).shape == (0, 2)
    assert flipped_fraction(rest, faces) == 0.0
    # fold the right half over at a slant so that it cuts through the left half
    folded = rest.copy()
    right = folded[:, 0] > 0.0
    folded[right, 0] = -folded[right, 0]
    folded[right, 2] = 0.3 * folded[right, 1]
    assert len(self_intersections(folded, faces)) > 0
    # laid flat on top, one layer over the other: flipped but not crossing
    folded[right, 2] = 0.05
    assert self_intersections(folded, faces).shape == (0, 2)
    assert flipped_fraction(folded, faces) == pytest.approx(0.5, abs=0.13)
    with pytest.raises(ValueError, match=r"faces must be an integer array of shape \(F, 3\)"):
        self_intersections(rest, faces.astype(float))
