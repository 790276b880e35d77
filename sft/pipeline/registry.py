"""The method registry and :func:`fit`, the one entry point that the CLI and the benchmark call.

Every method is ``estimate(obs, template, settings) -> FitResult`` with its own frozen settings
dataclass (a :class:`~sft.settings.Settings`), registered by name, so ``sft fit --method NAME
--set key=value``, ``sft bench --methods A,B`` and library users share it.

How a method fails (the rule every method follows):

- an *expected* failure on usable input (too few texture matches, no depth where the method needs
  it, a solver that ends infeasible, no network for this template) returns a failed
  :class:`~sft.result.FitResult` (``success=False``, falsy) whose ``message`` says why; a pipeline
  may then fall back to another estimate;
- input that no method could use (an empty mask, vertices of the wrong shape, a bad setting)
  raises :class:`~sft.errors.InputError` (or a subclass), whose message says what was expected and
  what came;
- anything else that escapes is a bug.
"""

from __future__ import annotations

import importlib
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Callable

from sft.errors import InputError
from sft.observation import Observation
from sft.result import FitResult
from sft.settings import Settings, field_paths, on_device, with_device
from sft.template import Template

__all__ = ["Method", "SPEEDS", "register_method", "get_method", "available_methods", "check_colour", "method_settings",
           "preset_for", "speed_of", "device_of", "fit"]

# The speed presets, fastest first: each method maps them to changes of its settings (``'default'``
# is its settings' defaults); a method without presets has only ``'default'``.
SPEEDS = ("fast", "default", "accurate")

# The module whose import registers the built-in methods; imported on first use of the registry so
# that `import sft` stays light.
_BUILTIN_MODULES = ("sft.pipeline.methods",)


@dataclass(frozen=True)
class Method:
    """A registered method: its ``name``, ``estimate(obs, template, settings) -> FitResult``, its
    ``settings`` class (constructible with no arguments: the defaults), a one-line ``description``,
    whether it ``needs_colour`` (it cannot run on a depth-only observation; the others run
    without their colour terms there) and its ``speeds``: ``{preset: {setting: value}}``, the
    changes each of :data:`SPEEDS` makes to the defaults (``'default'``: none)."""

    name: str
    estimate: Callable[[Observation, Template, Settings], FitResult]
    settings: type[Settings]
    description: str = ""
    needs_colour: bool = False
    speeds: Mapping[str, Mapping] | None = None

    def __post_init__(self) -> None:
        speeds = {"default": {}} if self.speeds is None else dict(self.speeds)
        unknown = set(speeds) - set(SPEEDS)
        if unknown or speeds.get("default"):
            raise ValueError(f"speeds of {self.name!r}: presets must be among {SPEEDS} and 'default' must change "
                             f"nothing, got {speeds}")
        speeds.setdefault("default", {})
        object.__setattr__(self, "speeds", speeds)


_REGISTRY: dict[str, Method] = {}


def register_method(name: str, *, settings: type[Settings], description: str = "", needs_colour: bool = False,
                    speeds: Mapping[str, Mapping] | None = None) -> Callable:
    """Decorator adding ``estimate(obs, template, settings) -> FitResult`` to the registry under
    ``name``, with its settings class; ``needs_colour``: :func:`fit` refuses a depth-only
    observation for it; ``speeds``: its presets (see :class:`Method`), each checked against the
    settings class here.

    Raises:
        ValueError: another function is already registered under ``name``, or ``settings`` is not a
            :class:`~sft.settings.Settings` subclass.
    """
    if not (isinstance(settings, type) and issubclass(settings, Settings)):
        raise ValueError(f"settings must be a Settings subclass, got {settings!r}")

    def decorator(fn: Callable[..., FitResult]) -> Callable[..., FitResult]:
        if name in _REGISTRY and _REGISTRY[name].estimate is not fn:
            raise ValueError(f"a method named {name!r} is already registered")
        entry = Method(name, fn, settings, description, needs_colour=bool(needs_colour), speeds=speeds)
        for changes in entry.speeds.values():
            settings().override(changes)  # a preset naming a setting the class lacks fails here
        _REGISTRY[name] = entry
        return fn

    return decorator


def _load_builtins() -> None:
    for module in _BUILTIN_MODULES:
        importlib.import_module(module)


def available_methods() -> dict[str, str]:
    """``{name: description}`` of every registered method."""
    _load_builtins()
    return {name: m.description for name, m in sorted(_REGISTRY.items())}


def get_method(name: str) -> Method:
    """The registered :class:`Method` called ``name``.

    Raises:
        InputError: no method has that name (the message lists them).
    """
    _load_builtins()
    if name not in _REGISTRY:
        raise InputError(f"unknown method {name!r}; available: {', '.join(sorted(_REGISTRY))}")
    return _REGISTRY[name]


def check_colour(method: str, has_rgb: bool) -> None:
    """Refuse a method that needs colour for a depth-only input (``has_rgb`` False).

    Raises:
        InputError: ``method`` needs colour and there is none (the message names the methods that
            run on depth alone), or an unknown method.
    """
    if not has_rgb and get_method(method).needs_colour:
        others = ", ".join(n for n, m in sorted(_REGISTRY.items()) if not m.needs_colour)
        raise InputError(f"method {method!r} needs colour (it fits texture matches found in the RGB image) and the "
                         f"observation is depth-only (no rgb.png / --rgb); methods that run on depth alone: {others}")


def preset_for(method: str, speed: str) -> str:
    """The preset ``method`` runs under a run-wide ``speed`` (``sft bench --speed``): ``speed``
    itself where the method has it, else ``'default'``.

    Raises:
        InputError: ``speed`` is none of :data:`SPEEDS`, or an unknown method.
    """
    if speed not in SPEEDS:
        raise InputError(f"speed must be one of {', '.join(SPEEDS)}, got {speed!r}")
    return speed if speed in get_method(method).speeds else "default"


def speed_of(method: str, settings: Settings) -> str | None:
    """The speed preset of ``method`` whose settings ``settings`` are, or None (none of them:
    settings changed by hand)."""
    where = device_of(settings)  # a preset run on another device is the same preset
    for speed in SPEEDS:
        if speed in get_method(method).speeds and with_device(method_settings(method, speed=speed), where) == settings:
            return speed
    return None


def device_of(settings: Settings) -> str:
    """Where a method with ``settings`` runs its torch work: the value of its ``device`` fields
    (``'cpu'`` when it has none).

    Raises:
        InputError: ``device`` fields that disagree (``--set`` changed one of them).
    """
    values = {p: _get(settings, p) for p in field_paths(settings, "device")}
    distinct = set(values.values())
    if len(distinct) > 1:
        raise InputError(f"the settings' device fields disagree: {values}; set them together with --device")
    return distinct.pop() if distinct else "cpu"


def _get(settings: Settings, path: str):
    value = settings
    for part in path.split("."):
        value = getattr(value, part)
    return value


def method_settings(method: str, settings: Settings | Mapping | None = None, overrides: Iterable[str] | Mapping = (),
                    *, speed: str = "default") -> Settings:
    """The settings object of ``method``: ``settings`` itself (an instance of the method's settings
    class), built from a mapping (:meth:`~sft.settings.Settings.from_dict`), or the defaults with
    the ``speed`` preset's changes; then ``overrides`` applied (``["refine.iterations=300"]``).

    Raises:
        InputError: settings of another class, an unknown key, a bad value, a speed preset the
            method does not have, or a preset other than ``'default'`` together with ``settings``.
    """
    entry = get_method(method)
    cls = entry.settings
    if speed not in entry.speeds:
        raise InputError(f"method {method!r} has the speed presets {', '.join(s for s in SPEEDS if s in entry.speeds)}; "
                         f"got {speed!r}")
    if speed != "default" and settings is not None:
        raise InputError(f"give either settings or a speed preset for {method!r}, not both (got speed {speed!r})")
    if settings is None:
        resolved = cls().override(entry.speeds[speed]) if entry.speeds[speed] else cls()
    elif isinstance(settings, cls):
        resolved = settings
    elif isinstance(settings, Mapping):
        resolved = cls.from_dict(settings)
    else:
        raise InputError(f"settings for {method!r} must be a {cls.__name__} or a mapping, got {type(settings).__name__}")
    return resolved.override(overrides) if overrides else resolved


def fit(observation: Observation, template: Template | None = None, *, method: str = "hybrid",
        settings: Settings | Mapping | None = None, speed: str = "default", device: str | None = None) -> FitResult:
    """Estimate the cloth's vertices from one observation.

    Args:
        observation: the view to explain.
        template: the cloth's template; the default 4 x 6 grid when omitted.
        method: a name from :func:`available_methods`.
        settings: the method's settings object (``sft.get_method(method).settings``), or a mapping
            of its fields (nested settings as mappings); its defaults when None.
        speed: one of the method's speed presets (``sft.get_method(method).speeds``, among
            :data:`SPEEDS`) when ``settings`` is None.
        device: where the method's torch work runs (``'cpu'``, ``'cuda'``): sets every ``device``
            field of its settings (:func:`sft.settings.with_device`; ``hybrid`` and ``optimize``:
            the refinement). None: as the settings say (the CPU by default). A method without
            such a field (the classical ones: Open3D, OpenCV, cvxpy) runs on the CPU.
            ``info['device']`` says where it ran.

    Returns:
        :class:`~sft.result.FitResult`; ``info['seconds']`` holds the wall time and ``settings`` the
        settings used, as JSON.

    Raises:
        InputError: an unknown method, settings that do not fit it, unusable input, a
            depth-only observation (``has_rgb`` False) for a method that needs colour, or a
            device this machine does not have.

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
    entry = get_method(method)
    resolved = method_settings(method, settings, speed=speed)
    resolved = on_device(resolved, device)
    where = device_of(resolved)
    check_colour(method, observation.has_rgb)
    start = time.perf_counter()
    result = entry.estimate(observation, template, resolved)
    result.info.setdefault("seconds", time.perf_counter() - start)
    result.info.setdefault("device", where)
    result.settings = resolved.to_dict()
    if result.vertices.shape != template.verts.shape:
        raise RuntimeError(
            f"method {method!r} returned vertices of shape {tuple(result.vertices.shape)}, expected {tuple(template.verts.shape)}"
        )
    return result
