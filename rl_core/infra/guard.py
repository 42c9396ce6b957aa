"""The one non-finite guard: a NaN/inf loss or gradient never reaches the weights, and never a checkpoint.

Used by the LM engine (one check per optimizer step), by PPO's and control's minibatch updates (through
:func:`guarded_clip_grad_norm`, the ``clip_grad_norm`` hook of :func:`rl_core.ppo.ppo_update`) and before every
checkpoint (:func:`check_finite_parameters`).

API::

    guard = NonFiniteGuard("sft", on_nonfinite="skip")      # or "stop"; max_consecutive=10
    if finite:
        guard.ok()                                           # resets the run of consecutive non-finite updates
    else:
        guard.skip_or_stop("loss", where="step 3 (epoch 0, ...)", hint="; the last good checkpoint is ...")
        # under "stop", or at the max_consecutive-th non-finite update in a row: raises NonFiniteError
        # (a one-line UserError: "sft: non-finite loss at step 3 ...; lower lr or set on_nonfinite: skip");
        # otherwise warns "warning: sft: non-finite loss at step 3 ...; update skipped" and counts it
    guard.skipped                                            # updates skipped so far (checkpoint it: state_dict)

    clip = guarded_clip_grad_norm(guard, clip_grad_norm_, where=lambda: f"step {step}")
    ppo_update(..., clip_grad_norm=clip)   # a non-finite norm drops that minibatch's gradients (AdamW then
                                           # skips parameters whose grad is None) or stops the run

    check_finite_parameters(model.named_parameters(), "sft", "step 4")   # before a checkpoint is written

Skipping keeps the data the update consumed consumed (the step still counts), so the run's data order and
length stay those of a clean run.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable, Iterable
from typing import Any, Literal

import torch

from rl_core.infra.config import UserError

__all__ = ["NonFiniteError", "NonFiniteGuard", "MAX_CONSECUTIVE_NONFINITE", "clip_grad_norm_",
           "guarded_clip_grad_norm", "check_finite_parameters"]

OnNonFinite = Literal["skip", "stop"]
MAX_CONSECUTIVE_NONFINITE = 10  # a run that only produces non-finite updates is stopped, whatever on_nonfinite says


class NonFiniteError(UserError):
    """A loss or gradient was NaN/inf and ``on_nonfinite`` is ``stop`` (or too many updates in a row were), or a
    parameter is non-finite when a checkpoint is due."""


def _stderr(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


class NonFiniteGuard:
    """Counts non-finite updates of one run; skips them or stops (see the module docstring).

    ``source`` starts every message (the stage or command: ``sft``, ``ppo``, ``control``); ``update`` names what
    a skip drops (``update``, ``minibatch update``); ``warn`` prints the warning (default: stderr).
    """

    def __init__(self, source: str, on_nonfinite: OnNonFinite = "skip", *,
                 max_consecutive: int = MAX_CONSECUTIVE_NONFINITE, update: str = "update",
                 warn: Callable[[str], None] = _stderr):
        if on_nonfinite not in ("skip", "stop"):
            raise ValueError(f"on_nonfinite must be 'skip' or 'stop', got {on_nonfinite!r}")
        self.source, self.on_nonfinite, self.max_consecutive = source, on_nonfinite, max_consecutive
        self.update, self.warn = update, warn
        self.skipped = 0
        self.consecutive = 0

    def ok(self) -> None:
        """A finite update: the run of consecutive non-finite ones ends."""
        self.consecutive = 0

    def skip_or_stop(self, what: str, *, where: str, hint: str = "") -> None:
        """A non-finite ``what`` (``loss``, ``gradient norm (nan)``) at ``where``: raise :class:`NonFiniteError`
        under ``stop`` or at the ``max_consecutive``-th in a row, else warn and count the skipped update.
        ``hint`` (``"; the last good checkpoint is ..."``) is appended to the error."""
        self.skipped += 1
        self.consecutive += 1
        if self.on_nonfinite == "stop":
            raise NonFiniteError(f"{self.source}: non-finite {what} at {where}{hint}; "
                                 "lower lr or set on_nonfinite: skip")
        if self.consecutive >= self.max_consecutive:
            raise NonFiniteError(f"{self.source}: {self.consecutive} non-finite {self.update}s in a row, the last "
                                 f"at {where}{hint}; lower lr or check the data")
        self.warn(f"warning: {self.source}: non-finite {what} at {where}; {self.update} skipped")

    def state_dict(self) -> dict[str, int]:
        return {"skipped": self.skipped, "consecutive": self.consecutive}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.skipped = int(state.get("skipped", 0))
        self.consecutive = int(state.get("consecutive", 0))


def clip_grad_norm_(params: Iterable[torch.nn.Parameter], max_norm: float) -> torch.Tensor:
    """``torch.nn.utils.clip_grad_norm_(params, max_norm)`` (L2 norm), bit for bit, without its per-call overhead
    when every gradient is a dense tensor on one device with one dtype (else it calls torch's).

    torch groups the gradients by device and dtype on every call and multiplies them by the clip coefficient
    even when that is exactly 1.0; on a control agent's 64-unit MLPs that is ~50 us a minibatch against ~13 here.
    The arithmetic is torch's: ``total = ||(||g_1||, ..., ||g_k||)||``; ``g *= min(max_norm / (total + 1e-6), 1)``
    (skipped for ``max_norm = inf``, where the factor is exactly 1).
    """
    params = list(params)
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return torch.tensor(0.0)
    first = grads[0]
    if any(g.is_sparse or g.device != first.device or g.dtype != first.dtype for g in grads):
        return torch.nn.utils.clip_grad_norm_(params, max_norm)
    with torch.no_grad():
        total = torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads)))
        if max_norm != math.inf:
            torch._foreach_mul_(grads, torch.clamp(max_norm / (total + 1e-6), max=1.0))
    return total


def guarded_clip_grad_norm(guard: NonFiniteGuard,
                           clip: Callable[[list[torch.nn.Parameter], float], Any] = clip_grad_norm_,
                           *, where: Callable[[], str]) -> Callable[[list[torch.nn.Parameter], float], float]:
    """A ``clip_grad_norm(params, max_norm) -> norm`` for :func:`rl_core.ppo.ppo_update`: ``clip`` (e.g.
    ``accelerator.clip_grad_norm_``), then the guard on the norm; a non-finite norm (a NaN/inf loss or gradient)
    sets every ``p.grad`` to None, so the optimizer step that follows leaves the weights as they are."""

    def clip_grad_norm(params: list[torch.nn.Parameter], max_norm: float) -> float:
        norm = float(clip(params, max_norm))
        if math.isfinite(norm):
            guard.ok()
        else:
            guard.skip_or_stop(f"loss or gradient (grad norm {norm})", where=where())
            for p in params:
                p.grad = None
        return norm

    return clip_grad_norm


def check_finite_parameters(named_parameters: Iterable[tuple[str, torch.Tensor]], source: str, where: str) -> None:
    """Raise :class:`NonFiniteError` naming the first non-finite floating-point tensor: a checkpoint of non-finite
    weights (an update that overflowed them) would poison every resume."""
    for name, p in named_parameters:
        # a sum is finite only if every element is (a NaN or inf makes it NaN or inf), and it is ~15x cheaper than
        # an elementwise isfinite over a 135M model (0.08 against 1.5 s); a sum that overflows from large finite
        # weights is checked element by element, so only real NaN/inf raise
        if p.is_floating_point() and not torch.isfinite(p.detach().sum()) and not torch.isfinite(p).all():
            raise NonFiniteError(f"{source}: parameter {name} is non-finite at {where}; checkpoint not written")
