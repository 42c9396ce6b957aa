"""Masked reductions: the only masked mean / var / whiten in the repository.

Contract (see the vocabulary in :mod:`rl_core`):

* ``x`` is any tensor, usually ``[B, T]`` or ``[T]`` with time on the last axis.
* ``mask`` is ``None`` (every element is real) or a 0/1 (or bool) tensor broadcastable to
  ``x``'s shape; an element is *real* where ``mask != 0``. Masks are selections, not weights.
* Masked-out elements never contribute, even when they hold ``nan``/``inf`` (padding positions
  often do): selection is done with ``torch.where``, not by multiplying, so ``0 * inf`` never
  appears.
* Reducing over an empty selection gives 0 (sum 0 divided by ``max(count, 1)``) rather than
  ``nan``, so a row or minibatch with no real step yields a zero loss and a zero gradient.

Nothing here modifies its inputs.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

__all__ = ["masked_sum", "masked_mean", "masked_var", "masked_whiten", "explained_variance"]

Dim = int | tuple[int, ...] | None


def _broadcast(x: torch.Tensor, mask: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
    """Return ``(x, keep)`` broadcast to one shape, ``keep`` boolean (True on real elements)."""
    if mask is None:
        return x, torch.ones_like(x, dtype=torch.bool)
    keep = mask if mask.dtype == torch.bool else mask != 0
    x, keep = torch.broadcast_tensors(x, keep)
    return x, keep


def _sum(x: torch.Tensor, dim: Dim) -> torch.Tensor:
    return x.sum() if dim is None else x.sum(dim=dim)


def _count(x: torch.Tensor, dim: Dim) -> int:
    """How many elements ``_sum(x, dim)`` adds into each of its results."""
    if dim is None:
        return x.numel()
    return math.prod(x.shape[d] for d in ((dim,) if isinstance(dim, int) else dim))


def masked_sum(x: torch.Tensor, mask: torch.Tensor | None = None, dim: Dim = None) -> torch.Tensor:
    """Sum of ``x`` over the real elements, over ``dim`` (``None``: all dims, a 0-d tensor).

    Naive loop (``dim=None``)::

        s = 0
        for i in all indices:
            if mask[i]: s += x[i]
    """
    x, keep = _broadcast(x, mask)
    return _sum(torch.where(keep, x, torch.zeros_like(x)), dim)


def masked_mean(x: torch.Tensor, mask: torch.Tensor | None = None, dim: Dim = None) -> torch.Tensor:
    """Mean of ``x`` over the real elements, over ``dim`` (``None``: all dims, a 0-d tensor).

    ``masked_sum(x, mask, dim) / max(count, 1)``; an empty selection gives 0.

    Naive loop (``dim=None``)::

        s, n = 0, 0
        for i in all indices:
            if mask[i]: s += x[i]; n += 1
        mean = s / max(n, 1)
    """
    if mask is None:  # every element is real: the same value without building and applying an all-true mask
        return _sum(x, dim) / max(_count(x, dim), 1)
    x, keep = _broadcast(x, mask)
    total = _sum(torch.where(keep, x, torch.zeros_like(x)), dim)
    count = _sum(keep.to(total.dtype), dim)
    return total / count.clamp(min=1)


def masked_var(x: torch.Tensor, mask: torch.Tensor | None = None, unbiased: bool = True) -> torch.Tensor:
    """Variance of ``x`` over all real elements (a 0-d tensor).

    ``unbiased=True`` applies Bessel's correction ``n / (n - 1)`` (as TRL's ``masked_var``).
    Degenerate selections (``n <= 1``) give 0 instead of raising or returning ``nan``; this keeps
    :func:`masked_whiten` finite on a minibatch with a single real element, and needs no
    host-device synchronisation.

    Naive loop::

        vals = [x[i] for i in all indices if mask[i]]
        mu = sum(vals) / len(vals)
        var = sum((v - mu) ** 2 for v in vals) / (len(vals) - 1 if unbiased else len(vals))
    """
    x, keep = _broadcast(x, mask)
    mean = masked_mean(x, keep)
    var = masked_mean((x - mean) ** 2, keep)
    if unbiased:
        n = keep.sum().to(var.dtype)
        # Bessel's correction; for n <= 1 the biased variance is 0, and the factor is 1.
        var = var * n / (n - 1).clamp(min=1)
    return var


def masked_whiten(
    x: torch.Tensor,
    mask: torch.Tensor | None = None,
    shift_mean: bool = True,
    eps: float = 1e-8,
    all_reduce: Callable[[torch.Tensor], torch.Tensor] | None = None,
) -> torch.Tensor:
    """Whiten ``x`` with the mean and (unbiased) variance of its real elements.

    ``(x - mean) / sqrt(var + eps)`` on real elements, with ``mean`` added back when
    ``shift_mean=False`` (TRL's convention: rescale only, keep the location). The result is
    exactly 0 on masked-out elements. Same shape as ``x`` broadcast with ``mask``.

    ``all_reduce(t) -> t summed over data-parallel workers`` makes the mean and variance those of the
    real elements of EVERY worker's ``x`` (each worker holding a shard of one batch): the same numbers
    one worker whitening the whole batch computes. ``None``: this ``x`` alone.

    Naive loop::

        mu, var = mean and unbiased var of {x[i] : mask[i]}
        out[i] = ((x[i] - mu) / sqrt(var + eps) + (0 if shift_mean else mu)) if mask[i] else 0
    """
    x, keep = _broadcast(x, mask)
    if all_reduce is None:
        mean = masked_mean(x, keep)
        var = masked_var(x, keep, unbiased=True)
    else:
        zero = torch.zeros_like(x)
        total, n = all_reduce(torch.stack([torch.where(keep, x, zero).sum(), keep.sum().to(x.dtype)])).unbind()
        mean = total / n.clamp(min=1)
        squares = all_reduce(torch.where(keep, (x - mean) ** 2, zero).sum())
        # the unbiased variance of the union, Bessel's correction as masked_var (n <= 1: 0)
        var = squares / (n - 1).clamp(min=1)
    whitened = (x - mean) * torch.rsqrt(var + eps)
    if not shift_mean:
        whitened = whitened + mean
    return torch.where(keep, whitened, torch.zeros_like(whitened))


def explained_variance(
    values: torch.Tensor, returns: torch.Tensor, mask: torch.Tensor | None = None
) -> float:
    """``1 - Var[returns - values] / Var[returns]`` over real elements, as a python float.

    1 is a perfect value function, 0 is no better than a constant, negative is worse. Like
    Stable-Baselines3's ``explained_variance`` it returns ``nan`` when ``Var[returns] == 0``
    (including an empty selection). Computed without gradient.
    """
    with torch.no_grad():
        values, returns = values.detach(), returns.detach()
        values, returns = torch.broadcast_tensors(values, returns)
        var_returns = float(masked_var(returns, mask, unbiased=False))
        if var_returns == 0.0 or not math.isfinite(var_returns):
            return float("nan")
        var_residual = float(masked_var(returns - values, mask, unbiased=False))
        return 1.0 - var_residual / var_returns
