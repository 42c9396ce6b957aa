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

from rl_core.kl import KLKind, kl_loss_terms
from rl_core.masked import masked_mean, masked_sum

__all__ = [
    "policy_gradient_loss",
    "ppo_clip_loss",
    "ppo_kl_penalty_loss",
    "value_loss",
    "entropy_loss",
    "aggregate_token_loss",
    "grpo_loss",
    "GRPO_LOSS_TYPES",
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
    """REINFORCE / actor-critic loss ``-masked_mean(logprobs * advantages)`` (Williams 1992; Mnih et al. 2016).

    ``advantages`` is whatever weights the score function: reward-to-go, reward-to-go minus a
    baseline, a TD error or GAE; the caller subtracts the baseline. Its gradient is
    ``-mean(A * grad log pi)``, the policy-gradient estimate.

    stats: ``{"policy_loss"}``.
    """
    _check_like("advantages", advantages, logprobs, "logprobs")
    _check_like("mask", mask, logprobs, "logprobs")
    loss = -masked_mean(logprobs * advantages.detach(), mask)
    return loss, {"policy_loss": _f(loss)}


def _clipped_surrogate(
    logprobs: torch.Tensor,
    old_logprobs: torch.Tensor,
    advantages: torch.Tensor,
    clip_low: float,
    clip_high: float,
) -> torch.Tensor:
    """Per-element ``-min(r A, clip(r, 1 - clip_low, 1 + clip_high) A)``, ``r = exp(logprobs - old)``."""
    advantages = advantages.detach()
    ratio = torch.exp(logprobs - old_logprobs.detach())
    pg_losses = -advantages * ratio
    pg_losses_clipped = -advantages * torch.clamp(ratio, 1.0 - clip_low, 1.0 + clip_high)
    return torch.maximum(pg_losses, pg_losses_clipped)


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
    loss = masked_mean(_clipped_surrogate(logprobs, old_logprobs, advantages, clip_eps, clip_eps), mask)
    stats = {"policy_loss": _f(loss), **_ratio_stats(logprobs, old_logprobs, mask, clip_eps)}
    return loss, stats


def ppo_kl_penalty_loss(
    logprobs: torch.Tensor,
    old_logprobs: torch.Tensor,
    advantages: torch.Tensor,
    kl_coef: float,
    mask: torch.Tensor | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """PPO with a KL penalty instead of clipping (Schulman et al. 2017, eq. 8).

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


# --------------------------------------------------------------------------------------------- GRPO
GRPO_LOSS_TYPES = ("grpo", "dapo", "dr_grpo", "bnpo")


def aggregate_token_loss(
    per_token: torch.Tensor,
    mask: torch.Tensor | None,
    loss_type: str,
    *,
    max_completion_length: int | None = None,
    num_items: float | torch.Tensor | None = None,
) -> torch.Tensor:
    """Reduce a ``[B, T]`` per-token loss to a scalar the way TRL 1.20's ``GRPOTrainer`` names them.

    * ``grpo``: mean over sequences of each sequence's mean over its tokens (Shao et al. 2024, eq. 3).
      A long sequence's tokens weigh less, the length bias Dr. GRPO points out.
    * ``bnpo``: sum over real tokens / number of real tokens in THIS batch (a token-level mean).
    * ``dapo``: sum over real tokens / ``num_items``, the number of real tokens in the whole batch the
      optimizer step spans, across gradient-accumulation micro-batches (Yu et al. 2025, DAPO, eq. 8);
      ``None`` is this batch's count (then it equals ``bnpo``). TRL's default.
    * ``dr_grpo``: sum over real tokens / (B * ``max_completion_length``), a constant normaliser (Liu et
      al. 2025, Dr. GRPO, sec. 3.1). ``max_completion_length`` is required.

    A further division by the number of accumulation steps (TRL does it for grpo, bnpo, dr_grpo) is the
    caller's business. Empty rows / an empty batch give 0, never nan.

    Naive loop::

        real = [[t for t in range(T) if mask[b][t]] for b in range(B)]
        grpo:    sum(sum(x[b][t] for t in real[b]) / max(len(real[b]), 1) for b in range(B)) / B
        bnpo:    sum(x[b][t] for b, t in every real) / max(count of real, 1)
        dapo:    sum(x[b][t] for b, t in every real) / max(num_items, 1)
        dr_grpo: sum(x[b][t] for b, t in every real) / (B * max_completion_length)
    """
    _check_like("mask", mask, per_token, "per_token")
    if per_token.dim() != 2:
        raise ValueError(f"per_token must be [B, T], got {tuple(per_token.shape)}")
    if loss_type == "grpo":
        return masked_mean(per_token, mask, dim=-1).mean()
    total = masked_sum(per_token, mask)
    if loss_type == "bnpo":
        return masked_mean(per_token, mask)
    if loss_type == "dapo":
        if num_items is None:
            return masked_mean(per_token, mask)
        return total / torch.as_tensor(num_items, dtype=total.dtype, device=total.device).clamp(min=1.0)
    if loss_type == "dr_grpo":
        if not max_completion_length or max_completion_length < 1:
            raise ValueError("loss_type='dr_grpo' needs max_completion_length >= 1")
        return total / (per_token.shape[0] * max_completion_length)
    raise ValueError(f"loss_type must be one of {'|'.join(GRPO_LOSS_TYPES)}, got {loss_type!r}")


def grpo_loss(
    logprobs: torch.Tensor,
    old_logprobs: torch.Tensor,
    advantages: torch.Tensor,
    mask: torch.Tensor | None = None,
    *,
    loss_type: str = "dapo",
    clip_eps: float = 0.2,
    clip_eps_high: float | None = None,
    ref_logprobs: torch.Tensor | None = None,
    kl_coef: float = 0.0,
    kl_kind: KLKind = "k3",
    kl_importance_correction: bool = True,
    max_completion_length: int | None = None,
    num_items: float | torch.Tensor | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """GRPO's clipped surrogate with its KL-in-the-loss term and a choice of token aggregation.

    Per token (Shao et al. 2024, eq. 3; TRL 1.20 ``GRPOTrainer._compute_loss``, token-level importance
    sampling, no vLLM correction):

        ``l_t = -min(r_t A, clip(r_t, 1 - clip_eps, 1 + clip_eps_high) A) + kl_coef * kl_t``

    with ``r_t = exp(logprobs - old_logprobs)``, ``clip_eps_high`` defaulting to ``clip_eps`` (DAPO's
    "clip-higher" sets it larger), and ``kl_t = kl_loss_terms(logprobs, ref_logprobs, kl_kind,
    old_logprobs=old_logprobs, importance_correction=kl_importance_correction)``: TRL's k3 times the ratio
    (``use_bias_correction_kl=True``, its default), the choice whose expected gradient is the exact
    gradient of KL(pi || ref) (docs/kl.md). Then :func:`aggregate_token_loss` with ``loss_type``.

    Args:
        logprobs, old_logprobs, ref_logprobs, mask: ``[B, T]``.
        advantages: ``[B, 1]`` (one per sequence, as GRPO) or ``[B, T]``.
        kl_coef: TRL's ``beta``; 0 = no KL term (then ``ref_logprobs`` is not needed).

    stats: ``policy_loss`` (the aggregated loss), ``approx_kl``, ``ratio``, ``clipfrac`` (as
    :func:`ppo_clip_loss`, with ``clip_eps``), ``clip_ratio/low_mean``, ``clip_ratio/high_mean``,
    ``clip_ratio/region_mean`` (TRL's: token fraction with ``r < 1 - clip_eps`` and ``A < 0``, resp.
    ``r > 1 + clip_eps_high`` and ``A > 0``, and either), ``kl`` (masked token mean of ``kl_t``; only
    when ``kl_coef != 0``).
    """
    _check_like("old_logprobs", old_logprobs, logprobs, "logprobs")
    _check_like("advantages", advantages, logprobs, "logprobs")
    _check_like("mask", mask, logprobs, "logprobs")
    clip_high = clip_eps if clip_eps_high is None else clip_eps_high
    per_token = _clipped_surrogate(logprobs, old_logprobs, advantages, clip_eps, clip_high)
    kl = None
    if kl_coef != 0.0:
        if ref_logprobs is None:
            raise ValueError("kl_coef != 0 needs ref_logprobs")
        _check_like("ref_logprobs", ref_logprobs, logprobs, "logprobs")
        kl = kl_loss_terms(logprobs, ref_logprobs, kl_kind, old_logprobs=old_logprobs,
                           importance_correction=kl_importance_correction)
        per_token = per_token + kl_coef * kl
    loss = aggregate_token_loss(per_token, mask, loss_type, max_completion_length=max_completion_length,
                                num_items=num_items)
    stats = {"policy_loss": _f(loss), **_ratio_stats(logprobs, old_logprobs, mask, clip_eps)}
    with torch.no_grad():
        ratio = torch.exp(logprobs.detach() - old_logprobs.detach())
        adv = torch.broadcast_to(advantages.detach(), ratio.shape)
        low = (ratio < 1.0 - clip_eps) & (adv < 0)
        high = (ratio > 1.0 + clip_high) & (adv > 0)
        stats["clip_ratio/low_mean"] = _f(masked_mean(low.to(ratio.dtype), mask))
        stats["clip_ratio/high_mean"] = _f(masked_mean(high.to(ratio.dtype), mask))
        stats["clip_ratio/region_mean"] = _f(masked_mean((low | high).to(ratio.dtype), mask))
        if kl is not None:
            stats["kl"] = _f(masked_mean(kl.detach(), mask))
    return loss, stats
