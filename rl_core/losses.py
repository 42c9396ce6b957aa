"""Policy-gradient, PPO, value and entropy losses.

Every function is pure and returns ``(loss, stats)``: ``loss`` a 0-d tensor to minimise, ``stats``
a dict of detached python floats with fixed names (``policy_loss``, ``approx_kl``, ``clipfrac``,
``ratio``, ``value_loss``, ``value_clipfrac``, ``entropy``).

Shapes: ``logprobs``, ``old_logprobs``, ``values``, ``old_values``, ``returns``, ``entropy`` are
``[B, T]`` (or ``[B]``, e.g. one action per sample in control). ``advantages`` and ``mask`` must have
the same number of dims as ``logprobs`` and broadcast to it: pass a per-sequence advantage as
``[B, 1]``, not ``[B]`` (a ``[B]`` tensor would silently broadcast along time when B == T, so it
is rejected). Means are token-level masked means (:func:`rl_core.masked.masked_mean`).

Data tensors (``old_logprobs``, ``advantages``, ``returns``, ``old_values``) are detached inside the
losses: they are constants of the objective, and a caller who passes ``advantages = returns -
values`` with ``values`` still attached must not push the policy loss into the critic.
"""

from __future__ import annotations

import torch

from rl_core.masked import masked_mean

__all__ = [
    "policy_gradient_loss",
    "ppo_clip_loss",
    "ppo_kl_penalty_loss",
    "value_loss",
    "entropy_loss",
]


def _check_like(name: str, x: torch.Tensor | None, ref: torch.Tensor, ref_name: str) -> None:
    if x is None:
        return
    try:
        ok = x.dim() == ref.dim() and torch.broadcast_shapes(x.shape, ref.shape) == ref.shape
    except RuntimeError:
        ok = False
    if not ok:
        raise ValueError(
            f"{name} has shape {tuple(x.shape)}, which does not match {ref_name} {tuple(ref.shape)} "
            f"(same number of dims, broadcastable; use [B, 1] for per-sequence tensors)"
        )


def _f(x: torch.Tensor) -> float:
    return float(x.detach())


def _ratio_stats(
    logprobs: torch.Tensor,
    old_logprobs: torch.Tensor,
    mask: torch.Tensor | None = None,
    clip_eps: float | None = None,
) -> dict[str, float]:
    """Diagnostics of the importance ratio r = pi / pi_old for samples from pi_old.

    ``approx_kl`` is the k3 estimate of KL(pi_old || pi), ``mean((r - 1) - log r)``; ``ratio`` the
    mean ratio; ``clipfrac`` (only when ``clip_eps`` is given) the fraction with ``|r - 1| > clip_eps``.
    """
    with torch.no_grad():
        logratio = logprobs.detach() - old_logprobs.detach()
        ratio = torch.exp(logratio)
        stats = {
            "approx_kl": _f(masked_mean((ratio - 1.0) - logratio, mask)),
            "ratio": _f(masked_mean(ratio, mask)),
        }
        if clip_eps is not None:
            stats["clipfrac"] = _f(masked_mean(((ratio - 1.0).abs() > clip_eps).to(ratio.dtype), mask))
    return stats


def policy_gradient_loss(
    logprobs: torch.Tensor, advantages: torch.Tensor, mask: torch.Tensor | None = None
) -> tuple[torch.Tensor, dict[str, float]]:
    """REINFORCE / actor-critic loss ``-masked_mean(logprobs * advantages)`` (seed notes sec. 2.3-2.6).

    ``advantages`` is whatever weights the score function: reward-to-go, reward-to-go minus a
    baseline, a TD error or GAE; the caller subtracts the baseline. Its gradient is
    ``-mean(A * grad log pi)``, the policy-gradient estimate.

    stats: ``{"policy_loss"}``.
    """
    _check_like("advantages", advantages, logprobs, "logprobs")
    _check_like("mask", mask, logprobs, "logprobs")
    loss = -masked_mean(logprobs * advantages.detach(), mask)
    return loss, {"policy_loss": _f(loss)}


def ppo_clip_loss(
    logprobs: torch.Tensor,
    old_logprobs: torch.Tensor,
    advantages: torch.Tensor,
    clip_eps: float,
    mask: torch.Tensor | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """PPO clipped surrogate (Schulman et al. 2017, eq. 7), negated to be minimised.

    ``ratio = exp(logprobs - old_logprobs)``;
    ``loss = masked_mean(max(-A * ratio, -A * clip(ratio, 1 - clip_eps, 1 + clip_eps)))``,
    i.e. ``-min(r A, clip(r) A)``. Where the clipped term is the active one the gradient is 0: an
    advantage-positive sample whose ratio is already above ``1 + clip_eps`` (or negative below
    ``1 - clip_eps``) gets no further push. At ratio 1 the loss is ``-mean(A)``.

    stats: ``policy_loss``, ``approx_kl`` (k3, ``mean((r - 1) - log r)``), ``clipfrac``
    (``mean(|r - 1| > clip_eps)``), ``ratio`` (mean r).
    """
    _check_like("old_logprobs", old_logprobs, logprobs, "logprobs")
    _check_like("advantages", advantages, logprobs, "logprobs")
    _check_like("mask", mask, logprobs, "logprobs")
    advantages = advantages.detach()
    ratio = torch.exp(logprobs - old_logprobs.detach())
    pg_losses = -advantages * ratio
    pg_losses_clipped = -advantages * torch.clamp(ratio, 1.0 - clip_eps, 1.0 + clip_eps)
    loss = masked_mean(torch.maximum(pg_losses, pg_losses_clipped), mask)
    stats = {"policy_loss": _f(loss), **_ratio_stats(logprobs, old_logprobs, mask, clip_eps)}
    return loss, stats


def ppo_kl_penalty_loss(
    logprobs: torch.Tensor,
    old_logprobs: torch.Tensor,
    advantages: torch.Tensor,
    kl_coef: float,
    mask: torch.Tensor | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """PPO with a KL penalty instead of clipping (Schulman et al. 2017, eq. 8; seed notes sec. 2.10).

    Maximises ``E[r A - kl_coef * KL(pi_old || pi)]`` with ``r = pi / pi_old``. The samples come
    from pi_old, so the per-sample KL is the k3 estimator ``(r - 1) - log r`` (unbiased because
    ``E_old[r] = 1``, and >= 0). ``loss = -masked_mean(r * A - kl_coef * ((r - 1) - log r))``.
    Adapt ``kl_coef`` between updates with :func:`rl_core.kl.ppo_penalty_coef_update`.

    stats: ``policy_loss``, ``approx_kl`` (the same k3 KL, mean), ``ratio``. (No ``clipfrac``: nothing
    is clipped.)
    """
    _check_like("old_logprobs", old_logprobs, logprobs, "logprobs")
    _check_like("advantages", advantages, logprobs, "logprobs")
    _check_like("mask", mask, logprobs, "logprobs")
    logratio = logprobs - old_logprobs.detach()
    ratio = torch.exp(logratio)
    kl = (ratio - 1.0) - logratio
    loss = -masked_mean(ratio * advantages.detach() - kl_coef * kl, mask)
    stats = {"policy_loss": _f(loss), **_ratio_stats(logprobs, old_logprobs, mask)}
    return loss, stats


def value_loss(
    values: torch.Tensor,
    returns: torch.Tensor,
    old_values: torch.Tensor | None = None,
    value_clip_eps: float | None = None,
    mask: torch.Tensor | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """Squared-error value loss, optionally clipped around the rollout's values.

    Unclipped: ``0.5 * masked_mean((values - returns)^2)``.
    Clipped (``value_clip_eps`` given; needs ``old_values``), as in OpenAI baselines PPO2 / TRL:
    ``v_clip = old_values + clamp(values - old_values, -eps, eps)``,
    ``0.5 * masked_mean(max((values - returns)^2, (v_clip - returns)^2))``.
    ``old_values`` is ignored when ``value_clip_eps`` is ``None``.

    stats: ``value_loss``; with clipping also ``value_clipfrac``, the fraction of elements where the
    clipped term is the larger one (TRL's ``vf_clipfrac``).
    """
    _check_like("returns", returns, values, "values")
    _check_like("mask", mask, values, "values")
    returns = returns.detach()
    losses = (values - returns) ** 2
    if value_clip_eps is None:
        loss = 0.5 * masked_mean(losses, mask)
        return loss, {"value_loss": _f(loss)}
    if old_values is None:
        raise ValueError("value_clip_eps needs old_values")
    _check_like("old_values", old_values, values, "values")
    old_values = old_values.detach()
    values_clipped = old_values + torch.clamp(values - old_values, -value_clip_eps, value_clip_eps)
    losses_clipped = (values_clipped - returns) ** 2
    loss = 0.5 * masked_mean(torch.maximum(losses, losses_clipped), mask)
    clipfrac = masked_mean((losses_clipped > losses).to(losses.dtype), mask)
    return loss, {"value_loss": _f(loss), "value_clipfrac": _f(clipfrac)}


def entropy_loss(
    entropy: torch.Tensor, mask: torch.Tensor | None = None
) -> tuple[torch.Tensor, dict[str, float]]:
    """``-masked_mean(entropy)``; add ``ent_coef * loss`` to the total to reward entropy.

    stats: ``entropy`` (the masked mean entropy, positive).
    """
    _check_like("mask", mask, entropy, "entropy")
    mean_entropy = masked_mean(entropy, mask)
    return -mean_entropy, {"entropy": _f(mean_entropy)}
