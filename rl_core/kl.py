"""KL estimators, KL-shaped rewards and KL-coefficient controllers.

The per-token KL penalty of RLHF (Ziegler et al. 2019; Stiennon et al. 2020; Ouyang et al. 2022)
keeps the policy near a reference model: each response token gets reward ``-kl_coef * kl_t`` and
the last real token also gets the reward model's ``score``.

Estimators (Schulman, "Approximating KL divergence", 2020): for samples x ~ pi and
``logr = log ref(x) - log pi(x)``,

* ``k1 = -logr``                     unbiased for KL(pi || ref), high variance, can be negative;
* ``k2 = logr**2 / 2``               biased (low bias when pi ~ ref), low variance, >= 0;
* ``k3 = (exp(logr) - 1) - logr``    unbiased (E_pi[exp(logr)] = 1), low variance, >= 0.

Those are properties of the VALUE. What a trainer needs is the GRADIENT of KL(pi_theta || ref), and that
depends on where the estimator goes (see docs/kl.md for the measured table):

* in the reward (:func:`kl_shaped_rewards`; a constant that weights grad log pi, the score-function
  gradient): k1 gives the exact gradient in expectation; k2 and k3 are biased.
* in the loss (:func:`kl_loss_terms` / :func:`kl_loss`, backpropagated through log pi at fixed samples,
  the pathwise use): k1 has zero expected gradient; k2 gives the exact gradient; k3 gives the gradient of
  the FORWARD KL(ref || pi), not of KL(pi || ref); k3 times the importance ratio ``pi / sg(pi_old)``
  (``importance_correction=True``; TRL 1.20's ``use_bias_correction_kl``, default on, after DeepSeek-AI
  2025, "DeepSeek-V3.2", arXiv:2512.02556, its unbiased KL estimate) gives the exact gradient, on- and
  off-policy.

Where the whole distribution is at hand (a small discrete action set, a diagonal Gaussian) the KL needs no
estimate: :func:`categorical_kl` and :func:`diag_gaussian_kl` are exact, per state. TRPO's trust region uses them
(Schulman et al. 2015, sec. 5: the KL between the action distributions at the sampled states).

Shapes: ``logprobs``, ``ref_logprobs``, ``mask`` are ``[B, T]`` (time last); ``scores`` is ``[B]``.
"""

from __future__ import annotations

from typing import Literal

import torch

from rl_core.masked import masked_mean, masked_sum

__all__ = [
    "kl_estimate",
    "categorical_kl",
    "diag_gaussian_kl",
    "kl_loss_terms",
    "kl_loss",
    "kl_shaped_rewards",
    "FixedKLController",
    "AdaptiveKLController",
    "ppo_penalty_coef_update",
]

KLKind = Literal["k1", "k2", "k3"]


def kl_estimate(
    logprobs: torch.Tensor, ref_logprobs: torch.Tensor, kind: KLKind = "k1"
) -> torch.Tensor:
    """Elementwise single-sample estimate of KL(pi || ref), for samples drawn from pi.

    Args:
        logprobs: log pi(x) of the sampled tokens/actions, any shape.
        ref_logprobs: log ref(x) of the same samples, same shape.
        kind: ``"k1"`` (-logr), ``"k2"`` (logr^2 / 2) or ``"k3"`` ((e^logr - 1) - logr).

    Returns:
        Tensor of the broadcast shape. No clamping is applied (a huge ``logr`` makes k3 overflow
        to ``inf``, which is the honest value of the estimate).
    """
    logr = ref_logprobs - logprobs
    if kind == "k1":
        return -logr
    if kind == "k2":
        return 0.5 * logr**2
    if kind == "k3":
        # expm1 is exact near logr = 0, where the policy starts (pi == ref).
        return torch.expm1(logr) - logr
    raise ValueError(f"kind must be one of 'k1', 'k2', 'k3', got {kind!r}")


def categorical_kl(logits_p: torch.Tensor, logits_q: torch.Tensor) -> torch.Tensor:
    """Exact KL(p || q) between categorical distributions given by (unnormalised) logits over the last dim.

    ``sum_a p_a (log p_a - log q_a)`` with ``p = softmax(logits_p)``; shapes ``[..., n]`` -> ``[...]``.
    Differentiable in both arguments (detach ``logits_p`` for KL(pi_old || pi_theta) in theta).

    Naive loop::

        for each row: lp, lq = log_softmax(logits_p), log_softmax(logits_q)
                      kl = sum(exp(lp[a]) * (lp[a] - lq[a]) for a in range(n))
    """
    log_p = torch.log_softmax(logits_p, dim=-1)
    log_q = torch.log_softmax(logits_q, dim=-1)
    return (log_p.exp() * (log_p - log_q)).sum(dim=-1)


def diag_gaussian_kl(mean_p: torch.Tensor, log_std_p: torch.Tensor, mean_q: torch.Tensor, log_std_q: torch.Tensor
                     ) -> torch.Tensor:
    """Exact KL(p || q) between diagonal Gaussians, summed over the last (action) dim.

    Per dim ``log(s_q / s_p) + (s_p^2 + (m_p - m_q)^2) / (2 s_q^2) - 1/2``; the four inputs broadcast
    (a state-independent ``log_std`` is ``[dim]``, the means ``[..., dim]``); returns ``[...]``.
    """
    var_ratio = torch.exp(2.0 * (log_std_p - log_std_q))
    mahalanobis = ((mean_p - mean_q) * torch.exp(-log_std_q)) ** 2
    return (log_std_q - log_std_p + 0.5 * (var_ratio + mahalanobis) - 0.5).sum(dim=-1)


def kl_loss_terms(
    logprobs: torch.Tensor,
    ref_logprobs: torch.Tensor,
    kind: KLKind = "k3",
    *,
    old_logprobs: torch.Tensor | None = None,
    importance_correction: bool = False,
) -> torch.Tensor:
    """Per-token KL penalty for the LOSS: differentiable in ``logprobs`` (the samples held fixed).

    ``kl_estimate(logprobs, ref_logprobs, kind)``, times ``exp(logprobs - sg(old_logprobs))`` when
    ``importance_correction`` (``old_logprobs`` defaults to ``logprobs`` itself, the on-policy case, where
    the ratio's value is 1 but its gradient is ``grad log pi``). The reference is a constant (detached).

    Expected gradients for samples x ~ pi_old (exact enumeration in ``tests/rl_core/test_kl.py``):

    * ``k1``: ``E[grad log pi] = 0`` on-policy -- no signal at all;
    * ``k2``: ``E[(log pi - log ref) grad log pi] = grad KL(pi || ref)`` on-policy;
    * ``k3``: ``E[(1 - ref / pi) grad log pi] = grad KL(ref || pi)`` (the forward KL) on-policy;
    * ``k3`` with ``importance_correction``: ``E_old[grad (pi / pi_old * k3)] = grad E_pi[k3] = grad
      KL(pi || ref)`` for any pi_old (k3 is unbiased, and the ratio moves the expectation to pi).

    Shapes: any, all three alike (``[B, T]`` for tokens). Returns the elementwise terms.
    """
    kl = kl_estimate(logprobs, ref_logprobs.detach(), kind)
    if importance_correction:
        old = logprobs if old_logprobs is None else old_logprobs
        kl = kl * torch.exp(logprobs - old.detach())
    return kl


def kl_loss(
    logprobs: torch.Tensor,
    ref_logprobs: torch.Tensor,
    mask: torch.Tensor | None = None,
    kind: KLKind = "k3",
    *,
    old_logprobs: torch.Tensor | None = None,
    importance_correction: bool = False,
) -> tuple[torch.Tensor, dict[str, float]]:
    """Token-level masked mean of :func:`kl_loss_terms`; add ``kl_coef * loss`` to a policy loss.

    stats: ``kl`` (the same mean, a float).
    """
    loss = masked_mean(
        kl_loss_terms(logprobs, ref_logprobs, kind, old_logprobs=old_logprobs,
                      importance_correction=importance_correction),
        mask,
    )
    return loss, {"kl": float(loss.detach())}


def kl_shaped_rewards(
    scores: torch.Tensor,
    logprobs: torch.Tensor,
    ref_logprobs: torch.Tensor,
    mask: torch.Tensor | None,
    kl_coef: float,
    kind: KLKind = "k1",
) -> tuple[torch.Tensor, dict[str, float]]:
    """Per-token RLHF rewards: ``-kl_coef * kl_t`` on every real token, plus ``score`` on the last.

    Args:
        scores: ``[B]`` sequence-level scores (reward-model outputs).
        logprobs: ``[B, T]`` policy log-probs of the sampled response tokens.
        ref_logprobs: ``[B, T]`` reference-model log-probs of the same tokens.
        mask: ``[B, T]``, 1 on real response tokens (``None`` = all real).
        kl_coef: KL penalty coefficient (``FixedKLController``/``AdaptiveKLController``'s ``.value``).
        kind: KL estimator, see :func:`kl_estimate`.

    Returns:
        ``(rewards, stats)``. ``rewards`` is ``[B, T]``: ``-kl_coef * kl_estimate`` where
        ``mask == 1``, and the score added at the LAST position with ``mask == 1`` in each row
        (holes in the mask are allowed; the score goes to the last 1). Masked positions hold exactly
        0. A row with no real token gets no score at all (its rewards are all 0).
        ``stats`` (python floats): ``"kl"`` mean over rows of the per-sequence summed KL,
        ``"non_score_reward"`` mean over rows of the summed ``-kl_coef * kl``, ``"scores"`` mean
        score (TRL's ``objective/kl``, ``objective/non_score_reward``, ``objective/scores``).

    Naive loop::

        for b in range(B):
            real = [t for t in range(T) if mask[b][t]]
            for t in range(T):
                rewards[b][t] = -kl_coef * kl[b][t] if mask[b][t] else 0
            if real:
                rewards[b][real[-1]] += scores[b]
    """
    kl = kl_estimate(logprobs, ref_logprobs, kind)
    scores = torch.as_tensor(scores, device=kl.device)
    if mask is None:
        keep = torch.ones_like(kl, dtype=torch.bool)
    else:
        keep = torch.broadcast_to(mask if mask.dtype == torch.bool else mask != 0, kl.shape)
    zeros = torch.zeros_like(kl)
    non_score = torch.where(keep, -kl_coef * kl, zeros)

    # Index of the last real token per row: max over t of (t if real else -1).
    T = kl.shape[-1]
    positions = torch.arange(T, device=kl.device).expand_as(kl)
    last = torch.where(keep, positions, torch.full_like(positions, -1)).amax(dim=-1)
    has_real = last >= 0
    score = torch.where(has_real, scores.to(kl.dtype), torch.zeros_like(scores, dtype=kl.dtype))
    # scatter (not scatter_) returns a new tensor; rows without a real token add 0 at index 0.
    score_rewards = zeros.scatter(-1, last.clamp(min=0).unsqueeze(-1), score.unsqueeze(-1))
    rewards = non_score + score_rewards

    with torch.no_grad():
        stats = {
            "kl": float(masked_sum(kl.detach(), keep, dim=-1).mean()),
            "non_score_reward": float(non_score.detach().sum(dim=-1).mean()),
            "scores": float(scores.detach().to(kl.dtype).mean()),
        }
    return rewards, stats


class FixedKLController:
    """Constant KL coefficient. ``update`` is a no-op; same interface as ``AdaptiveKLController``."""

    def __init__(self, kl_coef: float):
        self.value = float(kl_coef)

    def update(self, current_kl: float, n_steps: int) -> None:
        """No-op (the coefficient is fixed)."""

    def __repr__(self) -> str:
        return f"FixedKLController(kl_coef={self.value})"


class AdaptiveKLController:
    """Adaptive KL coefficient of Ziegler et al. 2019 (sec. 2.2), as in TRL/OpenAI lm-human-preferences.

    ``err = clip(current_kl / target - 1, -0.2, 0.2)``; ``value *= 1 + err * n_steps / horizon``.
    It moves ``value`` up when the measured KL is above ``target`` and down when below, by at most
    20% per ``horizon`` steps.
    """

    def __init__(self, init_kl_coef: float, target: float, horizon: float):
        if target <= 0 or horizon <= 0:
            raise ValueError("target and horizon must be > 0")
        self.value = float(init_kl_coef)
        self.target = float(target)
        self.horizon = float(horizon)

    def update(self, current_kl: float, n_steps: int) -> None:
        """Update ``value`` from the KL measured over the last ``n_steps`` samples."""
        proportional_error = min(max(float(current_kl) / self.target - 1.0, -0.2), 0.2)
        self.value *= 1.0 + proportional_error * n_steps / self.horizon

    def __repr__(self) -> str:
        return (
            f"AdaptiveKLController(value={self.value}, target={self.target}, horizon={self.horizon})"
        )


def ppo_penalty_coef_update(kl_coef: float, kl: float, target_kl: float) -> float:
    """PPO's adaptive KL-penalty rule (Schulman et al. 2017, sec. 4).

    Returns ``kl_coef / 2`` if ``kl < target_kl / 1.5``, ``kl_coef * 2`` if ``kl > target_kl * 1.5``,
    else ``kl_coef``. Pure: the caller keeps the coefficient.
    """
    if kl < target_kl / 1.5:
        return kl_coef / 2.0
    if kl > target_kl * 1.5:
        return kl_coef * 2.0
    return kl_coef
