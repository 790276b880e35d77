"""view.html in a real headless browser: it loads offline, draws the 3D scene and logs no errors."""

from __future__ import annotations

import re
import shutil
import subprocess
import time

import numpy as np
import pytest
import torch

import sft
from sft.pipeline.view import write_view

# A guard against a page that hangs the browser, not a speed target (the time is recorded as a
# property): browser start, page load and screenshot together took 10.5 s on a loaded 2-core machine.
MAX_SECONDS = 30.0
# Console lines (Chromium logs every level as "INFO:CONSOLE") that say the page went wrong.
_PAGE_ERROR = re.compile(r"Uncaught|\b\w*Error\b|WebGL is not supported|Failed to load", re.IGNORECASE)


def _chromium() -> str:
    for name in ("chromium", "chromium-browser"):
        path = shutil.which(name)
        if path:
            return path
    pytest.skip("no Chromium: the page was not checked in a browser")


@pytest.mark.slow
def test_page_in_headless_browser(tmp_path, record_property):
    browser = _chromium()
    obs = sft.Observation.load(sft.example_path("towel-fold"))
    truth = sft.Template.load(sft.example_path("towel-fold") / "gt_mesh.obj").verts
    vertices = truth + torch.tensor([0.0, 0.0, 0.02])
    page = write_view(tmp_path / "view", obs, sft.Template.grid(), vertices, truth=truth, title="towel")["view.html"]
    shot = tmp_path / "shot.png"
    command = [
        browser, "--headless=new", "--disable-gpu", "--no-sandbox", "--enable-logging=stderr", "--v=0",
        # WebGL through SwiftShader, the software renderer (there is no GPU); without the flag recent
        # Chromium versions warn that they will stop falling back to it.
        "--enable-unsafe-swiftshader",
        f"--user-data-dir={tmp_path / 'profile'}", "--no-first-run",
        "--virtual-time-budget=5000", f"--screenshot={shot}", "--window-size=800,600", page.resolve().as_uri(),
    ]
    start = time.perf_counter()
    done = subprocess.run(command, check=False, capture_output=True, text=True, timeout=60)
    seconds = time.perf_counter() - start
    record_property("browser_seconds", round(seconds, 2))
    print(f"headless Chromium: {seconds:.2f} s for start, load and screenshot")
    assert done.returncode == 0, done.stderr[-2000:]
    assert seconds < MAX_SECONDS
    console = [line for line in done.stderr.splitlines() if "CONSOLE" in line]
    errors = [line for line in console if _PAGE_ERROR.search(line)]
    assert not errors, "\n".join(errors)

    from PIL import Image

    with Image.open(shot) as im:
        image = np.asarray(im.convert("RGB"), dtype=np.float64)
    assert image.shape == (600, 800, 3)
    assert image.std() > 5.0 and (image < 250).any()  # not blank, not all white
    # The mesh is drawn by WebGL in the middle of the page (the legend and colour bar, drawn as SVG,
    # sit at the sides): there the error colours must show.
    h, w = image.shape[:2]
    centre = image[int(0.2 * h):int(0.8 * h), int(0.15 * w):int(0.7 * w)]
    coloured = (centre.max(-1) - centre.min(-1)) > 40
    assert coloured.mean() > 0.15, f"only {coloured.mean():.1%} of the centre is coloured: the 3D scene was not drawn"
