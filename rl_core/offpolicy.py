"""Off-policy value learning: TD targets, the Q-learning / clipped double-Q / soft targets, the
losses of DQN, DDPG/TD3 and SAC, Polyak averaging and the exploration schedule.

Shapes: a batch of B transitions ``(s, a, r, s', terminated)`` sampled from a replay buffer.
``rewards``, ``terminated`` and every per-transition value are ``[B]`` (any leading shape works for
the elementwise functions); action-values of all actions are ``[B, A]`` (actions last).

Episode ends follow :mod:`rl_core` (the same semantics as GAE):

* ``terminated = 1``: s' is terminal, its value is 0 -- **no bootstrap**;
* truncation (a time limit) is **not** an input: s' is a real state (the true final observation
  stored in the buffer, not the reset one), so the target bootstraps from it like any other step.
  A replay buffer therefore stores ``terminated`` only, never ``done``.

All functions except :func:`polyak_update` are pure: they read only their arguments, never modify
them in place, and losses return ``(loss, stats)`` with detached float stats. Targets are computed
by the caller under ``torch.no_grad()`` (they are regression targets, not differentiated through).
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Literal

import torch
import torch.nn.functional as F

__all__ = [
    "td_target",
    "q_learning_target",
    "clipped_double_q_target",
    "soft_q_target",
    "target_policy_smoothing",
    "q_regression_loss",
    "deterministic_actor_loss",
    "soft_actor_loss",
    "entropy_temperature_loss",
    "polyak_update",
    "linear_schedule",
]


def _not_terminal(terminated: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    return 1.0 - terminated.to(dtype=like.dtype, device=like.device)


def td_target(rewards: torch.Tensor, next_values: torch.Tensor, terminated: torch.Tensor,
              gamma: float) -> torch.Tensor:
    """One-step TD target ``y = r + gamma * (1 - terminated) * V(s')`` (Sutton & Barto 2018, eq. 6.2).

    ``next_values`` is whatever value the algorithm bootstraps from (max-Q, min of twin Qs, soft
    value); truncated transitions bootstrap like any other (see the module docstring). Naive loop::

        for i in range(B):
            y[i] = r[i] if terminated[i] else r[i] + gamma * next_values[i]
    """
    return rewards + gamma * _not_terminal(terminated, next_values) * next_values


def q_learning_target(rewards: torch.Tensor, next_q_target: torch.Tensor, terminated: torch.Tensor,
                      gamma: float, next_q_online: torch.Tensor | None = None) -> torch.Tensor:
    """DQN target (Mnih et al. 2015, Algorithm 1): ``r + gamma * max_a Q_target(s', a)``.

    With ``next_q_online`` (``[B, A]``, the online network at s'), the double-DQN target (van Hasselt
    et al. 2016, eq. 4): the online network picks the action, the target network values it,
    ``r + gamma * Q_target(s', argmax_a Q_online(s', a))``, which removes max-Q's upward bias.

    Args:
        rewards, terminated: ``[B]``.
        next_q_target: ``[B, A]`` target-network action-values at s'.
        next_q_online: ``[B, A]`` or ``None`` (plain DQN).
    """
    if next_q_online is None:
        next_values = next_q_target.amax(dim=-1)
    else:
        best = next_q_online.argmax(dim=-1, keepdim=True)
        next_values = next_q_target.gather(-1, best).squeeze(-1)
    return td_target(rewards, next_values, terminated, gamma)


def clipped_double_q_target(rewards: torch.Tensor, next_q1: torch.Tensor, next_q2: torch.Tensor,
                            terminated: torch.Tensor, gamma: float) -> torch.Tensor:
    """TD3's target (Fujimoto et al. 2018, eq. 10): ``r + gamma * min(Q1'(s', a'), Q2'(s', a'))``.

    ``next_q1``/``next_q2`` are ``[B]``: the two target critics at the (smoothed) target action a'.
    The minimum counters the overestimation that a single critic's maximisation builds up.
    """
    return td_target(rewards, torch.minimum(next_q1, next_q2), terminated, gamma)


def soft_q_target(rewards: torch.Tensor, next_q1: torch.Tensor, next_q2: torch.Tensor,
                  next_logprobs: torch.Tensor, terminated: torch.Tensor, gamma: float,
                  alpha: float | torch.Tensor) -> torch.Tensor:
    """SAC's target (Haarnoja et al. 2018, eq. 3 with twin critics, as in their 2018b version):
    ``r + gamma * (1 - terminated) * (min(Q1', Q2')(s', a') - alpha * log pi(a' | s'))``, a' ~ pi(. | s').

    All inputs ``[B]``; ``alpha`` the entropy temperature (a float or a 0-d tensor).
    """
    soft_values = torch.minimum(next_q1, next_q2) - alpha * next_logprobs
    return td_target(rewards, soft_values, terminated, gamma)


def target_policy_smoothing(actions: torch.Tensor, noise: torch.Tensor, noise_clip: float,
                            low: torch.Tensor | float, high: torch.Tensor | float) -> torch.Tensor:
    """TD3's target policy smoothing (Fujimoto et al. 2018, eq. 15):
    ``a' = clip(mu'(s') + clip(noise, -c, c), low, high)``.

    ``noise`` is drawn by the caller (``sigma * N(0, 1)``, same shape as ``actions`` ``[B, D]``), so
    this function stays pure and the caller's generator decides the randomness.
    """
    smoothed = actions + noise.clamp(-noise_clip, noise_clip)
    low_t = torch.as_tensor(low, dtype=actions.dtype)
    high_t = torch.as_tensor(high, dtype=actions.dtype)
    return torch.maximum(torch.minimum(smoothed, high_t), low_t)


def q_regression_loss(q: torch.Tensor, targets: torch.Tensor,
                      kind: Literal["huber", "mse"] = "mse") -> tuple[torch.Tensor, dict[str, float]]:
    """Critic loss ``mean(l(Q(s, a) - y))``: ``huber`` (smooth L1 with delta 1, DQN's error clipping,
    Mnih et al. 2015, Methods) or ``mse`` (``0.5 * (Q - y)^2``, the DDPG/TD3/SAC critic loss).

    ``q``: ``[B]`` or ``[K, B]`` (K critics against the same ``targets`` ``[B]``; the loss is the sum
    over critics of each critic's mean, as in TD3 and SAC). ``targets`` are treated as constants.
    Stats: ``value_loss``, ``q`` (mean prediction), ``td_abs`` (mean |Q - y|).
    """
    targets = targets.detach()
    if kind == "huber":
        per = F.smooth_l1_loss(q, targets.expand_as(q), reduction="none", beta=1.0)
    elif kind == "mse":
        per = 0.5 * (q - targets) ** 2
    else:
        raise ValueError(f"kind must be 'huber' or 'mse', got {kind!r}")
    loss = per.mean(dim=-1).sum()
    with torch.no_grad():
        stats = {"value_loss": float(loss), "q": float(q.mean()), "td_abs": float((q - targets).abs().mean())}
    return loss, stats


def deterministic_actor_loss(q: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
    """Deterministic policy gradient (Silver et al. 2014; Lillicrap et al. 2016, eq. 6):
    ``-mean_s Q(s, mu(s))``; ``q`` is ``[B]``, differentiable through the actor's action."""
    loss = -q.mean()
    return loss, {"policy_loss": float(loss.detach())}


def soft_actor_loss(q1: torch.Tensor, q2: torch.Tensor, logprobs: torch.Tensor,
                    alpha: float | torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
    """SAC policy loss (Haarnoja et al. 2018, eq. 7 with the reparameterisation of eq. 11):
    ``mean(alpha * log pi(a|s) - min(Q1, Q2)(s, a))`` for a = f(eps; s) ~ pi, all inputs ``[B]``."""
    loss = (alpha * logprobs - torch.minimum(q1, q2)).mean()
    return loss, {"policy_loss": float(loss.detach()), "entropy": float(-logprobs.detach().mean())}


def entropy_temperature_loss(log_alpha: torch.Tensor, logprobs: torch.Tensor,
                             target_entropy: float) -> tuple[torch.Tensor, dict[str, float]]:
    """SAC's automatic temperature (Haarnoja et al. 2018b, eq. 18):
    ``J(alpha) = mean(-alpha * (log pi(a|s) + H_target))``, minimised over ``log alpha`` (the
    parameter kept positive through exp). ``logprobs`` ``[B]`` are constants here."""
    loss = -(log_alpha.exp() * (logprobs.detach() + target_entropy)).mean()
    return loss, {"alpha_loss": float(loss.detach()), "alpha": float(log_alpha.detach().exp())}


@torch.no_grad()
def polyak_update(target: Iterable[torch.Tensor], online: Iterable[torch.Tensor], tau: float) -> None:
    """``target <- (1 - tau) * target + tau * online``, IN PLACE on ``target`` (Lillicrap et al.
    2016, Algorithm 1). ``tau = 1`` is DQN's hard copy (Mnih et al. 2015). The one function here that
    mutates: averaging a network's weights is what it is for. Naive loop::

        for t, o in zip(target, online):
            t.copy_((1 - tau) * t + tau * o)
    """
    target, online = list(target), list(online)
    if len(target) != len(online):
        raise ValueError(f"target has {len(target)} tensors, online {len(online)}")
    if tau == 1.0:
        torch._foreach_copy_(target, online)
    else:
        # one fused kernel over all tensors instead of a Python loop (per-step cost of SAC/TD3)
        torch._foreach_lerp_(target, online, tau)


def linear_schedule(start: float, end: float, duration: int, step: int) -> float:
    """Linear interpolation from ``start`` (step 0) to ``end`` (step ``duration``), then ``end``:
    DQN's epsilon-greedy exploration schedule (Mnih et al. 2015, Methods: 1 to 0.1 over the first
    million frames). ``duration <= 0`` gives ``end`` at once."""
    if duration <= 0 or step >= duration:
        return float(end)
    return float(start + (end - start) * max(step, 0) / duration)
