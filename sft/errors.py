"""Errors raised for bad user input: subclasses of the built-in ones, so callers may catch either."""

from __future__ import annotations

__all__ = ["InputError"]


class InputError(ValueError):
    """A file or value given by the user is unusable; the message names it and says why."""
