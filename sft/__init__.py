"""sft: shape from template for cloth.

Recover a deformed cloth as a deformed copy of a known template mesh from one RGB-D view.

    >>> import sft
    >>> obs = sft.Observation.load(sft.example_path("towel"))
    >>> result = sft.fit(obs, sft.Template.grid(), method="template")
"""

from sft.camera import Camera
from sft.errors import InputError
from sft.pipeline.registry import available_methods, fit, get_method, register_method
from sft.result import FitResult
from sft.examples import example_path
from sft.observation import Observation
from sft.template import Template
from sft.versions import __version__

__all__ = [
    "Camera",
    "FitResult",
    "InputError",
    "Observation",
    "Template",
    "available_methods",
    "example_path",
    "fit",
    "get_method",
    "register_method",
    "track",
    "TrackSettings",
    "__version__",
]


def __getattr__(name: str):
    # The tracker pulls in every method; import it when it is first asked for.
    if name in ("track", "TrackSettings"):
        from sft.pipeline import track as _track

        return getattr(_track, name)
    raise AttributeError(f"module 'sft' has no attribute {name!r}")
