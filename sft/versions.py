"""The versions of ``sft`` and the libraries whose behaviour its results depend on."""

from __future__ import annotations

import platform

__all__ = ["__version__", "library_versions"]

__version__ = "0.1.0"


def library_versions() -> dict[str, str]:
    """``{name: version}`` of sft, Python, torch, kornia, Open3D and NumPy, as written into results."""
    import kornia
    import numpy as np
    import torch

    from sft._open3d import o3d

    return {
        "sft": __version__, "python": platform.python_version(), "torch": torch.__version__,
        "kornia": kornia.__version__, "open3d": o3d.__version__, "numpy": np.__version__,
    }
