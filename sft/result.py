"""What every method returns: :class:`FitResult`."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

__all__ = ["FitResult"]


@dataclass
class FitResult:
    """What a method returns.

    Attributes:
        vertices: (V, 3) estimated world positions (the template's rest shape when the method failed).
        method: registry name of the method.
        success: False when the method could not produce an estimate; ``message`` says why.
        message: a human-readable reason or summary.
        info: method-specific details (losses, match counts, solver status, timings), JSON-serialisable.
        settings: the method's settings as JSON (:meth:`sft.settings.Settings.to_dict`), set by
            :func:`sft.fit`; ``sft.get_method(method).settings.from_dict(settings)`` rebuilds them.

    A failed result is falsy, so ``if not result: print(result.message)`` works.
    """

    vertices: torch.Tensor
    method: str
    success: bool = True
    message: str = ""
    info: dict = field(default_factory=dict)
    settings: dict | None = None

    def __bool__(self) -> bool:
        return self.success
