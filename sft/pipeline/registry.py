"""The method registry and :func:`fit`, the one entry point that the CLI and the benchmark call.

Every method has one signature, ``estimate(obs, template, **options) -> FitResult``, and is looked up
by name, so ``sft fit --method NAME``, ``sft bench --methods A,B`` and library users share it.
"""

from __future__ import annotations

import importlib
import time
from typing import Callable

import torch

from sft.observation import Observation
from sft.result import FitResult
from sft.template import Template

__all__ = ["FitResult", "register_method", "get_method", "available_methods", "fit"]

# The module whose import registers the built-in methods; imported on first use of the registry so
# that `import sft` stays light.
_BUILTIN_MODULES = ("sft.pipeline.methods",)

_REGISTRY: dict[str, tuple[Callable[..., FitResult], str]] = {}


def register_method(name: str, *, description: str = "") -> Callable:
    """Decorator adding ``estimate(obs, template, **options) -> FitResult`` to the registry."""

    def decorator(fn: Callable[..., FitResult]) -> Callable[..., FitResult]:
        if name in _REGISTRY and _REGISTRY[name][0] is not fn:
            raise ValueError(f"a method named {name!r} is already registered")
        _REGISTRY[name] = (fn, description)
        return fn

    return decorator


def _load_builtins() -> None:
    for module in _BUILTIN_MODULES:
        importlib.import_module(module)


def available_methods() -> dict[str, str]:
    """``{name: description}`` of every registered method."""
    _load_builtins()
    return {name: desc for name, (_, desc) in sorted(_REGISTRY.items())}


def get_method(name: str) -> Callable[..., FitResult]:
    _load_builtins()
    if name not in _REGISTRY:
        raise ValueError(f"unknown method {name!r}; available: {', '.join(sorted(_REGISTRY))}")
    return _REGISTRY[name][0]


def fit(observation: Observation, template: Template | None = None, *, method: str = "hybrid", **options) -> FitResult:
    """Estimate the cloth's vertices from one observation.

    Args:
        observation: the view to explain.
        template: the cloth's template; the default 4 x 6 grid when omitted.
        method: a name from :func:`available_methods`.
        **options: passed to the method.

    Returns:
        :class:`FitResult`; ``info['seconds']`` holds the wall time.

    Example:
        >>> import sft
        >>> obs = sft.Observation.load(sft.example_path("towel"))
        >>> result = sft.fit(obs, method="template")
        >>> tuple(result.vertices.shape)
        (651, 3)
    """
    if not isinstance(observation, Observation):
        raise TypeError(f"observation must be an sft.Observation, got {type(observation).__name__}")
    template = Template.grid() if template is None else template
    if not isinstance(template, Template):
        raise TypeError(f"template must be an sft.Template, got {type(template).__name__}")
    estimate = get_method(method)
    start = time.perf_counter()
    result = estimate(observation, template, **options)
    result.info.setdefault("seconds", time.perf_counter() - start)
    if result.vertices.shape != template.verts.shape:
        raise RuntimeError(
            f"method {method!r} returned vertices of shape {tuple(result.vertices.shape)}, expected {tuple(template.verts.shape)}"
        )
    return result
