"""Input checks shared by the geometry ops (private).

Every public op calls these first, so a wrong shape or dtype fails with a message that says what
was expected and what came, instead of a broadcasting error deep inside the computation.
"""

from __future__ import annotations

import torch

__all__: list[str] = []


def _shape(x: torch.Tensor) -> str:
    return str(tuple(x.shape))


def check_tensor(x: object, name: str) -> torch.Tensor:
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    return x


def check_float(x: torch.Tensor, name: str) -> None:
    if not x.dtype.is_floating_point:
        raise TypeError(f"{name} must be a floating point tensor, got {x.dtype}")


def check_points(x: object, name: str, *, dims: int | None = 3, symbol: str = "V") -> torch.Tensor:
    """Check a batched point tensor of shape (B, symbol, dims); dims=None allows any last size."""
    x = check_tensor(x, name)
    last = "D" if dims is None else str(dims)
    if x.ndim != 3 or (dims is not None and x.shape[-1] != dims):
        raise ValueError(f"{name} must have shape (B, {symbol}, {last}), got {_shape(x)}")
    check_float(x, name)
    return x


def check_index(x: object, name: str, *, cols: int, symbol: str, num_verts: int | None = None) -> torch.Tensor:
    """Check an integer index tensor of shape (symbol, cols); return it as torch.long."""
    x = check_tensor(x, name)
    if x.ndim != 2 or x.shape[1] != cols:
        raise ValueError(f"{name} must have shape ({symbol}, {cols}), got {_shape(x)}")
    if x.dtype.is_floating_point or x.dtype.is_complex or x.dtype == torch.bool:
        raise TypeError(f"{name} must be an integer tensor (torch.long), got {x.dtype}")
    x = x.long()
    if x.numel() > 0:
        lo, hi = int(x.min()), int(x.max())
        if lo < 0:
            raise ValueError(f"{name} must hold non-negative vertex indices, got a minimum of {lo}")
        if num_verts is not None and hi >= num_verts:
            raise ValueError(
                f"{name} indexes vertex {hi}, but there are only {num_verts} vertices (valid: 0..{num_verts - 1})"
            )
    return x


def check_faces(faces: object, num_verts: int | None = None) -> torch.Tensor:
    return check_index(faces, "faces", cols=3, symbol="F", num_verts=num_verts)


def check_edges(edges: object, num_verts: int | None = None) -> torch.Tensor:
    return check_index(edges, "edges", cols=2, symbol="E", num_verts=num_verts)


def check_num_verts(num_verts: object) -> int:
    if isinstance(num_verts, bool) or not isinstance(num_verts, int):
        raise TypeError(f"num_verts must be an int, got {type(num_verts).__name__}")
    if num_verts < 0:
        raise ValueError(f"num_verts must be >= 0, got {num_verts}")
    return num_verts


def check_choice(value: object, name: str, choices: tuple[str, ...]) -> str:
    if value not in choices:
        raise ValueError(f"{name} must be one of {set(choices)}, got {value!r}")
    return value  # type: ignore[return-value]


def safe_norm(v: torch.Tensor, dim: int = -1, keepdim: bool = False) -> torch.Tensor:
    """Euclidean norm whose value and gradient are 0 (not NaN) where v is 0.

    d||v||/dv = v/||v|| is undefined at v = 0; sqrt's backward there gives inf * 0 = NaN. Taking the
    sqrt of a harmless 1 in those entries and selecting 0 afterwards keeps both passes finite.
    """
    sq = (v * v).sum(dim=dim, keepdim=keepdim)
    ok = sq > torch.finfo(v.dtype).tiny
    return torch.where(ok, torch.sqrt(torch.where(ok, sq, torch.ones_like(sq))), torch.zeros_like(sq))


def safe_normalize(v: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """v / ||v||, and 0 with a zero gradient where v is 0 (a degenerate face or vertex)."""
    sq = (v * v).sum(dim=dim, keepdim=True)
    ok = sq > torch.finfo(v.dtype).tiny
    norm = torch.sqrt(torch.where(ok, sq, torch.ones_like(sq)))
    return torch.where(ok, v / norm, torch.zeros_like(v))


def safe_divide(num: torch.Tensor, den: torch.Tensor) -> torch.Tensor:
    """num / den, and 0 (with a zero gradient) where den is 0."""
    ok = den.abs() > torch.finfo(den.dtype).tiny
    return torch.where(ok, num / torch.where(ok, den, torch.ones_like(den)), torch.zeros_like(num))
