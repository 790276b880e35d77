r"""Chamfer distance between batched point sets (report eq. 9), masked, weighted and chunked.

.. math:: d(X, Y) = \frac{\sum_{i} w_i\, \min_{j} \|x_i - y_j\|^2}{\sum_i w_i}
                  + \frac{\sum_{j} v_j\, \min_{i} \|y_j - x_i\|^2}{\sum_j v_j},

with the minima over valid points only, and weights :math:`w_i, v_j` (1 by default, 0 for masked
points). With unit weights and no masks this is eq. 9 exactly: the mean over each set of the squared
distance to the nearest point of the other set, summed over the two directions.

The nearest neighbours are searched without autograd, then the distances to the chosen neighbours
are recomputed exactly from the gathered points. On CPU the search builds a KD-tree (SciPy's
``cKDTree``) over the valid target points, which is cheaper than the dense search at the
refinement's sizes and far cheaper on large clouds. On other devices (or with
``search='matmul'``) it is one batched matmul per chunk of rows, so that one block of the (N, M)
distance matrix stays under about 128 MiB (B x rows x M values). The gradient is therefore
that of :math:`\|x_i - y_{\pi(i)}\|^2` with the neighbour assignment :math:`\pi` held fixed, which
is the gradient of the minimum wherever the minimum is unique, and nothing of size N x M is kept for
the backward pass.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ._checks import check_choice, check_float, check_points, check_tensor, safe_divide, safe_norm

__all__ = ["ChamferResult", "chamfer_distance"]

_CHUNK_BYTES = 128 * 2**20  # budget for one block of pairwise distances
_SEARCHES = ("auto", "kdtree", "matmul")
_KDTREE_MIN_POINTS = 64  # below this the dense search is as fast and needs no copy to NumPy


@dataclass(frozen=True)
class ChamferResult:
    """Result of :func:`chamfer_distance`.

    Attributes
    ----------
    distance : torch.Tensor
        ``x_to_y + y_to_x`` reduced over the batch: shape () for 'mean' and 'sum', (B,) for 'none'.
    x_to_y : torch.Tensor
        Shape (B,): weighted mean over valid ``x`` of the (squared) distance to the nearest valid ``y``.
    y_to_x : torch.Tensor
        Shape (B,): the same from ``y`` to ``x``.
    x_nn : torch.Tensor
        Long tensor of shape (B, N): index into ``y`` of each point's nearest neighbour, -1 for masked
        points or when ``y`` has no valid point.
    y_nn : torch.Tensor
        Long tensor of shape (B, M): index into ``x``, likewise.
    """

    distance: torch.Tensor
    x_to_y: torch.Tensor
    y_to_x: torch.Tensor
    x_nn: torch.Tensor
    y_nn: torch.Tensor

    def detach(self) -> "ChamferResult":
        """A copy with every tensor detached from the autograd graph."""
        return ChamferResult(*(t.detach() for t in (self.distance, self.x_to_y, self.y_to_x, self.x_nn, self.y_nn)))


def _nearest(src: torch.Tensor, dst: torch.Tensor, dst_valid: torch.Tensor) -> torch.Tensor:
    """Index (B, N) of the nearest valid dst point for every src point (0 if dst has none).

    argmin_j ||x - y_j||^2 = argmin_j (||y_j||^2 - 2 x.y_j): one batched matmul per chunk of rows.
    Both sets are first shifted by the same centre, so the cancellation error of this expansion is
    relative to the size of the cloud, not to its distance from the origin (a depth cloud 2 m away
    would otherwise blur neighbours closer than about 1 mm in float32). Only the choice of
    neighbour comes from here; the returned distances are recomputed exactly by the caller.
    """
    b, n, _ = src.shape
    m = dst.shape[1]
    if n == 0 or m == 0:
        return torch.zeros((b, n), dtype=torch.long, device=src.device)
    rows = max(1, _CHUNK_BYTES // max(1, b * m * src.element_size()))
    out = []
    with torch.no_grad():
        centre = dst.detach().mean(dim=1, keepdim=True)
        src_c = src.detach() - centre
        dst_c = dst.detach() - centre
        sq = (dst_c * dst_c).sum(-1).masked_fill(~dst_valid, float("inf")).unsqueeze(1)  # (B, 1, M)
        dst_t = dst_c.transpose(1, 2)
        for s in range(0, n, rows):
            d = torch.baddbmm(sq, src_c[:, s : s + rows], dst_t, alpha=-2.0)
            out.append(d.min(dim=-1).indices)  # min() is faster than argmin() on CPU
            del d  # free this block before the next one is allocated
    return torch.cat(out, dim=1)


def _nearest_kdtree(src: torch.Tensor, dst: torch.Tensor, dst_valid: torch.Tensor) -> torch.Tensor:
    """As :func:`_nearest`, by a KD-tree over each batch element's valid dst points (CPU tensors)."""
    from scipy.spatial import cKDTree

    b, n, _ = src.shape
    out = torch.zeros((b, n), dtype=torch.long)
    src_np, dst_np, valid_np = src.detach().double().numpy(), dst.detach().double().numpy(), dst_valid.numpy()
    for i in range(b):
        keep = valid_np[i].nonzero()[0]
        if n == 0 or len(keep) == 0:
            continue
        _, idx = cKDTree(dst_np[i, keep]).query(src_np[i])
        out[i] = torch.from_numpy(keep[idx])
    return out


def _direction(
    src: torch.Tensor,
    dst: torch.Tensor,
    src_valid: torch.Tensor,
    dst_valid: torch.Tensor,
    src_w: torch.Tensor | None,
    squared: bool,
    kdtree: bool,
) -> tuple[torch.Tensor, torch.Tensor]:
    nn = _nearest_kdtree(src, dst, dst_valid) if kdtree else _nearest(src, dst, dst_valid)
    valid = src_valid & dst_valid.any(dim=1, keepdim=True)  # nothing to match against -> not counted
    if dst.shape[1] == 0:
        return src.new_zeros(src.shape[0]), torch.full_like(nn, -1)
    nearest = torch.gather(dst, 1, nn.unsqueeze(-1).expand(-1, -1, dst.shape[-1]))
    diff = src - nearest
    dist = (diff * diff).sum(-1) if squared else safe_norm(diff)
    w = valid.to(src.dtype) if src_w is None else src_w * valid.to(src.dtype)
    # where(), not a product, so an inf/NaN at a masked point cannot leak into the sum
    num = torch.where(valid, w * dist, torch.zeros_like(dist)).sum(dim=1)
    value = safe_divide(num, w.sum(dim=1))
    return value, torch.where(valid, nn, torch.full_like(nn, -1))


def _check_mask(mask: object, name: str, shape: tuple[int, int], device: torch.device) -> torch.Tensor:
    if mask is None:
        return torch.ones(shape, dtype=torch.bool, device=device)
    mask = check_tensor(mask, name)
    if mask.dtype != torch.bool:
        raise TypeError(f"{name} must be a bool tensor, got {mask.dtype}")
    if tuple(mask.shape) != shape:
        raise ValueError(f"{name} must have shape {shape}, got {tuple(mask.shape)}")
    return mask.to(device)


def _check_weights(w: object, name: str, shape: tuple[int, int], like: torch.Tensor) -> torch.Tensor | None:
    if w is None:
        return None
    w = check_tensor(w, name)
    check_float(w, name)
    if tuple(w.shape) != shape:
        raise ValueError(f"{name} must have shape {shape}, got {tuple(w.shape)}")
    if bool((w < 0).any()):
        raise ValueError(f"{name} must be non-negative, got a minimum of {float(w.min()):.3g}")
    return w.to(device=like.device, dtype=like.dtype)


def chamfer_distance(
    x: torch.Tensor,
    y: torch.Tensor,
    *,
    x_mask: torch.Tensor | None = None,
    y_mask: torch.Tensor | None = None,
    x_weights: torch.Tensor | None = None,
    y_weights: torch.Tensor | None = None,
    squared: bool = True,
    reduction: str = "mean",
    search: str = "auto",
) -> ChamferResult:
    r"""Two-sided Chamfer distance (report eq. 9), see the module docstring for the formula.

    Parameters
    ----------
    x : torch.Tensor
        Float tensor of shape (B, N, D).
    y : torch.Tensor
        Float tensor of shape (B, M, D), same dtype as ``x``.
    x_mask, y_mask : torch.Tensor, optional
        Bool tensors of shape (B, N) and (B, M); False points neither count in the means nor serve as
        nearest neighbours (padding of ragged point clouds).
    x_weights, y_weights : torch.Tensor, optional
        Non-negative float tensors of shape (B, N) and (B, M): each direction becomes a weighted mean.
    squared : bool, default True
        Use squared Euclidean distances (eq. 9); False uses plain distances (zero distances then give a
        zero gradient, not NaN).
    reduction : {'mean', 'sum', 'none'}, default 'mean'
        How ``distance`` combines the batch: mean, sum, or per element (B,).
    search : {'auto', 'kdtree', 'matmul'}, default 'auto'
        How nearest neighbours are found: a KD-tree (CPU tensors only), the chunked dense search, or
        ``'auto'``: the KD-tree on CPU when both sets have at least 64 points, all finite, else
        dense. Both are exact; they can differ only in which of equally near points they pick.

    Returns
    -------
    ChamferResult
        ``distance``, the per-batch directions ``x_to_y`` and ``y_to_x`` (B,), and the nearest-neighbour
        indices ``x_nn`` (B, N) and ``y_nn`` (B, M). A direction whose source or target has no valid
        point (or whose weights sum to 0) is 0.

    Examples
    --------
    >>> x = torch.zeros(1, 1, 3, requires_grad=True)
    >>> y = torch.tensor([[[0.0, 0.0, 2.0], [5.0, 5.0, 5.0]]])
    >>> res = chamfer_distance(x, y, y_mask=torch.tensor([[True, False]]))
    >>> res.x_to_y, res.y_to_x, res.distance  # doctest: +ELLIPSIS
    (tensor([4.], grad_fn=<...>), tensor([4.], grad_fn=<...>), tensor(8., grad_fn=<...>))
    >>> res.distance.backward()
    """
    x = check_points(x, "x", dims=None, symbol="N")
    y = check_points(y, "y", dims=None, symbol="M")
    if y.shape[0] != x.shape[0] or y.shape[2] != x.shape[2]:
        raise ValueError(
            f"y must have shape (B, M, D) with B={x.shape[0]}, D={x.shape[2]} as in x, got {tuple(y.shape)}"
        )
    if y.dtype != x.dtype:
        raise TypeError(f"x and y must have the same dtype, got {x.dtype} and {y.dtype}")
    if y.device != x.device:
        raise ValueError(f"x and y must be on the same device, got {x.device} and {y.device}")
    reduction = check_choice(reduction, "reduction", ("mean", "sum", "none"))
    search = check_choice(search, "search", _SEARCHES)
    if search == "kdtree" and x.device.type != "cpu":
        raise ValueError(f"search='kdtree' needs CPU tensors, got {x.device}; use 'matmul' or 'auto'")
    b, n, _ = x.shape
    m = y.shape[1]
    kdtree = search == "kdtree" or (search == "auto" and x.device.type == "cpu" and min(n, m) >= _KDTREE_MIN_POINTS)
    # The dense search tolerates non-finite points (they match arbitrarily), a KD-tree does not.
    if kdtree and not (bool(torch.isfinite(x).all()) and bool(torch.isfinite(y).all())):
        if search == "kdtree":
            raise ValueError("search='kdtree' needs finite points, got NaN or inf in x or y")
        kdtree = False
    xm = _check_mask(x_mask, "x_mask", (b, n), x.device)
    ym = _check_mask(y_mask, "y_mask", (b, m), x.device)
    xw = _check_weights(x_weights, "x_weights", (b, n), x)
    yw = _check_weights(y_weights, "y_weights", (b, m), x)

    x_to_y, x_nn = _direction(x, y, xm, ym, xw, squared, kdtree)
    y_to_x, y_nn = _direction(y, x, ym, xm, yw, squared, kdtree)
    per = x_to_y + y_to_x
    if reduction == "mean":
        distance = per.mean() if b > 0 else per.sum()
    elif reduction == "sum":
        distance = per.sum()
    else:
        distance = per
    return ChamferResult(distance=distance, x_to_y=x_to_y, y_to_x=y_to_x, x_nn=x_nn, y_nn=y_nn)
