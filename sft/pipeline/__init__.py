"""Pipelines: the method registry, :func:`fit`, fitting observation folders, and the methods that
compose the estimators (``optimize``, ``hybrid`` and its start search)."""

from sft.pipeline.registry import available_methods, fit, get_method, register_method

__all__ = ["available_methods", "fit", "get_method", "register_method"]
