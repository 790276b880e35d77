"""Settings objects: frozen dataclasses, validated on construction, that round-trip through JSON.

Every method, renderer and pipeline takes its options as one :class:`Settings` subclass; a
pipeline's settings nest its parts' settings (``HybridSettings.refine`` is a ``RefineSettings``).

- ``settings.to_dict()`` gives plain JSON types (nested settings as dicts, tuples as lists);
- ``Cls.from_dict(d)`` builds it back, refusing an unknown key before any computation;
- ``settings.override(["refine.iterations=300"])`` applies ``--set`` strings (dotted paths,
  values read as JSON, else as plain strings).

A subclass checks its values in ``_check()``, which ``__post_init__`` calls; bad values raise
:class:`~sft.errors.InputError` saying what was expected and what came.

    >>> from sft.render.splat import SplatSettings
    >>> s = SplatSettings().override(["sigma=0.7"])
    >>> SplatSettings.from_dict(s.to_dict()) == s
    True
"""

from __future__ import annotations

import dataclasses
import json
import os
import types
import typing
from collections.abc import Iterable, Mapping
from typing import Any, TypeVar

from sft.errors import InputError

__all__ = ["Settings", "check_bool", "check_choice", "check_device", "check_positive", "check_range", "check_int",
           "field_paths", "on_device", "parse_assignments", "resolve_device", "with_device"]

S = TypeVar("S", bound="Settings")


class Settings:
    """Base of the settings dataclasses (subclasses are ``@dataclass(frozen=True)``)."""

    def __post_init__(self) -> None:
        self._check()

    def _check(self) -> None:
        """Raise :class:`InputError` for an unusable value (subclasses override)."""

    # ----------------------------------------------------------------------------- JSON
    def to_dict(self) -> dict:
        """Plain JSON types: nested settings as dicts, tuples as lists, paths as strings."""
        return {f.name: _plain(getattr(self, f.name)) for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls: type[S], data: Mapping[str, Any] | None, *, _path: str = "") -> S:
        """Build from :meth:`to_dict`'s output, or a part of it: missing keys keep ``cls``'s defaults,
        nested ones included (``{"refine": {"iterations": 300}}`` for ``HybridSettings`` keeps
        hybrid's other refinement settings).

        Raises:
            InputError: a key that is not a setting of ``cls`` (named with its dotted path, and the
                valid keys listed), or a value that the settings refuse.
        """
        data = {} if data is None else data
        if not isinstance(data, Mapping):
            raise InputError(f"{_path or cls.__name__}: expected an object of settings, got {type(data).__name__} {data!r}")
        fields = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - set(fields))
        if unknown:
            raise InputError(f"unknown setting(s) {', '.join(_path + k for k in unknown)} for {cls.__name__}; "
                             f"valid: {', '.join(_path + k for k in fields)}")
        hints = typing.get_type_hints(cls)
        kwargs = {}
        for name, value in data.items():
            default = _default(fields[name])
            if isinstance(default, Settings) and isinstance(value, Mapping):
                # a part of nested settings changes this class's default for them, not their class's
                value = {**default.to_dict(), **value}
            kwargs[name] = _coerce(hints.get(name), value, f"{_path}{name}")
        return cls(**kwargs)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=1)

    # ----------------------------------------------------------------------------- changes
    def replace(self: S, **changes) -> S:
        """A copy with ``changes`` (validated like a new object)."""
        return dataclasses.replace(self, **changes)

    def override(self: S, assignments: Iterable[str] | Mapping[str, Any]) -> S:
        """A copy with ``--set``-style changes: ``["refine.iterations=300", "starts=all"]`` or a
        ``{dotted.key: value}`` mapping. Values are read as JSON (``300``, ``true``, ``[0.2, 0.02]``,
        ``null``), and as a string when they are not JSON.

        Raises:
            InputError: a malformed assignment or an unknown key (with the valid keys).
        """
        items = parse_assignments(assignments) if not isinstance(assignments, Mapping) else dict(assignments)
        nested: dict = self.to_dict()
        for key, value in items.items():
            node, parts = nested, key.split(".")
            for i, part in enumerate(parts[:-1]):
                child = node.get(part) if isinstance(node, dict) else None
                if not isinstance(child, dict):
                    if isinstance(node, dict) and part in node:
                        break  # a value that is not nested settings (e.g. a preset name): let from_dict say so
                    raise InputError(f"unknown setting {'.'.join(parts[:i + 1])!r} for {type(self).__name__}; "
                                     f"valid: {', '.join(sorted(node))}")
                node = child
            else:
                if parts[-1] not in node:
                    prefix = ".".join(parts[:-1])
                    raise InputError(f"unknown setting {key!r} for {type(self).__name__}; valid: "
                                     f"{', '.join((prefix + '.' if prefix else '') + k for k in node)}")
                node[parts[-1]] = value
                continue
            raise InputError(f"setting {key!r}: {'.'.join(parts[:i + 1])!r} is a value, not a group of settings")
        return type(self).from_dict(nested)


def parse_assignments(assignments: Iterable[str]) -> dict[str, Any]:
    """``["a.b=1", "c=x"]`` -> ``{"a.b": 1, "c": "x"}`` (values as JSON, else strings)."""
    out = {}
    for text in assignments:
        if not isinstance(text, str) or "=" not in text:
            raise InputError(f"expected a setting as KEY=VALUE (for example refine.iterations=300), got {text!r}")
        key, raw = (part.strip() for part in text.split("=", 1))
        if not key:
            raise InputError(f"expected a setting as KEY=VALUE, got {text!r} (no key)")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        out[key] = value
    return out


def _default(f: dataclasses.Field):
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None


def _plain(value):
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if isinstance(value, Settings):
        return value.to_dict()
    if isinstance(value, (tuple, list)):
        return [_plain(v) for v in value]
    if isinstance(value, Mapping):
        return {k: _plain(v) for k, v in value.items()}
    return value


def _settings_type(hint) -> type[Settings] | None:
    """The Settings class in a type hint (``X``, ``X | str``, ``X | None``), if there is one."""
    if isinstance(hint, type) and issubclass(hint, Settings):
        return hint
    for arg in typing.get_args(hint):
        found = _settings_type(arg)
        if found is not None:
            return found
    return None


def _is_tuple(hint) -> bool:
    """Whether a type hint is a tuple (``tuple[...]``, or one inside ``X | None``)."""
    origin = typing.get_origin(hint)
    if origin is tuple or hint is tuple:
        return True
    return origin in (typing.Union, types.UnionType) and any(_is_tuple(a) for a in typing.get_args(hint))


def _coerce(hint, value, path: str):
    """A JSON value as the field's type: nested settings from dicts, tuples from lists."""
    kind = _settings_type(hint)
    if kind is not None and isinstance(value, Mapping):
        return kind.from_dict(value, _path=path + ".")
    if isinstance(value, list) and _is_tuple(hint):
        return tuple(value)
    return value


# --------------------------------------------------------------------------------- checks
def check_bool(name: str, value) -> None:
    if not isinstance(value, bool):
        raise InputError(f"{name} must be true or false, got {value!r}")


def check_choice(name: str, value, choices) -> None:
    if value not in choices:
        raise InputError(f"{name} must be one of {sorted(choices)}, got {value!r}")


def check_positive(name: str, value, *, allow_zero: bool = False) -> None:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and (value >= 0 if allow_zero else value > 0)
    if not ok:
        raise InputError(f"{name} must be a {'non-negative' if allow_zero else 'positive'} number, got {value!r}")


def check_int(name: str, value, *, minimum: int = 0) -> None:
    if not (isinstance(value, int) and not isinstance(value, bool) and value >= minimum):
        raise InputError(f"{name} must be an integer >= {minimum}, got {value!r}")


def check_range(name: str, value, lo: float, hi: float, *, lo_open: bool = False, hi_open: bool = False) -> None:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    ok = ok and (value > lo if lo_open else value >= lo) and (value < hi if hi_open else value <= hi)
    if not ok:
        raise InputError(f"{name} must lie in {'(' if lo_open else '['}{lo}, {hi}{')' if hi_open else ']'}, got {value!r}")


def check_device(name: str, value) -> None:
    """``value`` must be a device string torch can parse (``'cpu'``, ``'cuda'``, ``'cuda:1'``);
    whether this machine has that device is checked where it is used (:func:`resolve_device`), so
    settings made on a GPU machine still load on another."""
    import torch

    try:
        ok = isinstance(value, str) and torch.device(value) is not None
    except (RuntimeError, ValueError):
        ok = False
    if not ok:
        raise InputError(f"{name} must be a torch device such as 'cpu' or 'cuda', got {value!r}")


def resolve_device(name: str, value: str):
    """The ``torch.device`` that ``value`` names, on this machine.

    Raises:
        InputError: not a device string, or a CUDA device that torch does not see here.
    """
    import torch

    check_device(name, value)
    device = torch.device(value)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise InputError(f"{name} is {value!r}, but torch sees no CUDA device here (torch {torch.__version__}, "
                             f"torch.cuda.is_available() is False); use 'cpu'")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise InputError(f"{name} is {value!r}, but torch sees {torch.cuda.device_count()} CUDA device(s)")
    return device


def field_paths(settings: Settings, name: str, *, _prefix: str = "") -> tuple[str, ...]:
    """Dotted paths of every field called ``name`` in ``settings`` and in the settings it nests
    (``('refine.device',)`` for ``HybridSettings`` and ``'device'``)."""
    out: list[str] = []
    for f in dataclasses.fields(settings):
        value = getattr(settings, f.name)
        if f.name == name:
            out.append(_prefix + f.name)
        elif isinstance(value, Settings):
            out.extend(field_paths(value, name, _prefix=f"{_prefix}{f.name}."))
    return tuple(out)


def with_device(settings: S, device: str) -> S:
    """``settings`` with every ``device`` field (:func:`field_paths`) set to ``device``; unchanged
    when it has none (a method whose work does not run on torch devices)."""
    paths = field_paths(settings, "device")
    return settings.override({p: device for p in paths}) if paths else settings


def on_device(settings: S, device: str | None, *, name: str = "device") -> S:
    """``settings`` to run on ``device`` (:func:`with_device`), after checking that this machine has
    it (:func:`resolve_device`, errors naming the option ``name``); unchanged when ``device`` is None.

    Raises:
        InputError: not a device string, or a CUDA device that torch does not see here.
    """
    if device is None:
        return settings
    resolve_device(name, device)
    return with_device(settings, device)
