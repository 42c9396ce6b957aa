"""Returns and advantages: reward-to-go, GAE, and the group baselines of GRPO and RLOO.

Shapes: time is the last axis. ``rewards``, ``values``, ``next_values``, ``terminated``, ``done`` and
``mask`` are ``[B, T]`` (or ``[T]``; any leading batch shape works). Flags may be bool or 0/1
floats. Episode-end semantics (see :mod:`rl_core`):

* ``terminated[t] = 1``: s_{t+1} is terminal, so its value is 0 -- **no bootstrap**.
* ``truncated[t] = 1``: the episode was cut by a time limit; s_{t+1} is a real state and we
  **bootstrap** from ``next_values[t] = V(s_{t+1})`` (the true final observation, not the reset one).
* ``done[t] = terminated[t] or truncated[t]``: an episode ended after step t, so nothing from
  step t+1 (which belongs to the next episode) flows back -- **cut the trace**.

Group baselines take ``scores`` laid out as consecutive groups: ``[N * group_size]`` where
``scores[g * group_size : (g + 1) * group_size]`` are the completions of prompt g.

All functions are pure: they read only their arguments and never modify them in place.
"""

from __future__ import annotations

import torch

__all__ = [
    "reward_to_go",
    "gae",
    "group_advantages",
    "leave_one_out_advantages",
    "scaled_group_advantages",
    "combine_rewards",
    "REWARD_SCALINGS",
    "REWARD_AGGREGATIONS",
]


def _as_float(flag: torch.Tensor | None, like: torch.Tensor) -> torch.Tensor:
    """0/1 float copy of a bool/int/float flag tensor, zeros if ``None``."""
    if flag is None:
        return torch.zeros_like(like)
    return flag.to(dtype=like.dtype, device=like.device)


def reward_to_go(
    rewards: torch.Tensor,
    gamma: float,
    done: torch.Tensor | None = None,
    last: torch.Tensor | float | None = None,
) -> torch.Tensor:
    """Discounted reward-to-go ``G_t = r_t + gamma * (1 - done_t) * G_{t+1}``.

    Args:
        rewards: ``[B, T]`` (or ``[T]``).
        gamma: discount in [0, 1].
        done: ``[B, T]`` flags, 1 where an episode ended after step t (the sum is cut there);
            ``None`` = no episode ends inside the window.
        last: ``G_T``, the value after the final step, shape ``[B]`` (``[]`` for ``[T]`` input) or
            a float; default 0. Pass ``V(s_T)`` to bootstrap a rollout that was cut mid-episode.
            It is used only if the last step is not done.

    Returns:
        ``[B, T]`` returns, dtype of ``rewards``.

    This is the REINFORCE "reward to go" (Williams 1992; Sutton and Barto 2018, eq. 13.8). Naive loop::

        for b in range(B):
            G = last[b]
            for t in reversed(range(T)):
                G = rewards[b][t] + gamma * (1 - done[b][t]) * G
                out[b][t] = G
    """
    not_done = 1.0 - _as_float(done, rewards)
    if last is None:
        g = torch.zeros_like(rewards[..., 0])
    else:
        g = torch.as_tensor(last, dtype=rewards.dtype, device=rewards.device).expand_as(rewards[..., 0])
    out = []
    for t in reversed(range(rewards.shape[-1])):
        g = rewards[..., t] + gamma * not_done[..., t] * g
        out.append(g)
    if not out:
        return rewards.clone()
    return torch.stack(out[::-1], dim=-1)


def gae(
    rewards: torch.Tensor,
    values: torch.Tensor,
    next_values: torch.Tensor,
    terminated: torch.Tensor | None,
    done: torch.Tensor | None,
    gamma: float,
    lam: float,
    mask: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Generalised Advantage Estimation (Schulman et al. 2016, eq. 16).

    Args:
        rewards: ``[B, T]`` r_t.
        values: ``[B, T]`` V(s_t).
        next_values: ``[B, T]`` V(s_{t+1}) of the TRUE next observation: for a truncated step, the
            final observation before the env reset; for the last rollout step, the bootstrap value.
            (Where ``terminated[t]`` it is ignored.)
        terminated: ``[B, T]`` flags, no bootstrap after step t. ``None`` = never.
        done: ``[B, T]`` flags, ``terminated or truncated``: the lambda-trace is cut after step t.
            ``None`` = never. ``done`` must be set wherever ``terminated`` is.
        gamma, lam: discount and GAE lambda in [0, 1].
        mask: optional ``[B, T]``, 1 on real steps. Masked steps get advantage and return 0 and do
            not propagate: the step before a masked one sees ``A_{t+1} = 0`` (the trace is cut).
            Its ``delta`` still bootstraps from ``next_values``, so for a language-model response
            (mask 1 on response tokens, then padding) pass ``next_values = values[:, 1:]`` padded
            with 0 at the end and ``terminated = done = 1`` at the last real token (or zero
            ``next_values`` there).

    Returns:
        ``(advantages, returns)``, both ``[B, T]``; ``returns = advantages + values`` (the value
        target, TD(lambda)); both are 0 where ``mask == 0``.

    With ``lam = 1`` the advantage is the Monte-Carlo return (bootstrapped at truncations and at
    the end of the window) minus V; with ``lam = 0`` it is the one-step TD error.

    Vectorised over the batch, recursive over time. Naive loop::

        for b in range(B):
            A = 0
            for t in reversed(range(T)):
                if not mask[b][t]:
                    A = 0
                else:
                    delta = rewards[b][t] + gamma * (1 - terminated[b][t]) * next_values[b][t] - values[b][t]
                    A = delta + gamma * lam * (1 - done[b][t]) * A
                adv[b][t] = A
                ret[b][t] = A + values[b][t] if mask[b][t] else 0
    """
    not_terminated = 1.0 - _as_float(terminated, rewards)
    not_done = 1.0 - _as_float(done, rewards)
    # One-step TD error, delta_t = r_t + gamma * V(s_{t+1}) - V(s_t)  (GAE paper, eq. 10).
    deltas = rewards + gamma * not_terminated * next_values - values
    keep = None
    if mask is not None:
        keep = torch.broadcast_to(mask if mask.dtype == torch.bool else mask != 0, rewards.shape)
    zero = torch.zeros_like(rewards[..., 0])
    a = zero
    out = []
    for t in reversed(range(rewards.shape[-1])):
        # A_t = delta_t + gamma * lam * (1 - done_t) * A_{t+1}  (GAE paper, eq. 16, as a recursion).
        a = deltas[..., t] + gamma * lam * not_done[..., t] * a
        if keep is not None:
            a = torch.where(keep[..., t], a, zero)
        out.append(a)
    if not out:
        return torch.zeros_like(rewards), torch.zeros_like(rewards)
    advantages = torch.stack(out[::-1], dim=-1)
    returns = advantages + values
    if keep is not None:
        returns = torch.where(keep, returns, torch.zeros_like(returns))
    return advantages, returns


def _groups(scores: torch.Tensor, group_size: int) -> torch.Tensor:
    if group_size < 1:
        raise ValueError(f"group_size must be >= 1, got {group_size}")
    if scores.numel() % group_size != 0:
        raise ValueError(
            f"scores has {scores.numel()} elements, not a multiple of group_size={group_size}"
        )
    return scores.reshape(-1, group_size)


def group_advantages(
    scores: torch.Tensor,
    group_size: int,
    normalize_std: bool = True,
    eps: float = 1e-8,
) -> torch.Tensor:
    """GRPO advantages: each score minus its group's mean, divided by the group's std.

    Args:
        scores: ``[N * group_size]``, consecutive groups of ``group_size`` completions per prompt.
        group_size: completions per prompt (>= 2 when ``normalize_std``).
        normalize_std: divide by ``std_group + eps`` (GRPO, Shao et al. 2024; unbiased std as TRL).
            ``False`` gives mean-centring only (Dr. GRPO, Liu et al. 2025).
        eps: added to the std.

    Returns:
        Advantages with the shape of ``scores``.

    Naive loop::

        for g in range(N):
            s = scores[g * G:(g + 1) * G]
            mu = sum(s) / G
            sd = sqrt(sum((x - mu) ** 2 for x in s) / (G - 1))
            adv[g * G + i] = (s[i] - mu) / (sd + eps) if normalize_std else s[i] - mu
    """
    if normalize_std and group_size < 2:
        raise ValueError("group_advantages with normalize_std=True needs group_size >= 2")
    s = _groups(scores, group_size)
    adv = s - s.mean(dim=1, keepdim=True)
    if normalize_std:
        adv = adv / (s.std(dim=1, keepdim=True, unbiased=True) + eps)
    return adv.reshape(scores.shape)


def leave_one_out_advantages(scores: torch.Tensor, group_size: int) -> torch.Tensor:
    """RLOO advantages (Ahmadian et al. 2024): each score minus the mean of the others in its group.

    ``A_i = s_i - (sum_j s_j - s_i) / (G - 1)``, which equals ``G / (G - 1) * (s_i - mean)``.

    Args:
        scores: ``[N * group_size]``, consecutive groups.
        group_size: G >= 2 (``ValueError`` otherwise: there is no "other" sample).

    Returns:
        Advantages with the shape of ``scores``.

    Naive loop::

        for g in range(N):
            for i in range(G):
                others = [scores[g * G + j] for j in range(G) if j != i]
                adv[g * G + i] = scores[g * G + i] - sum(others) / (G - 1)
    """
    if group_size < 2:
        raise ValueError(f"leave_one_out_advantages needs group_size >= 2, got {group_size}")
    s = _groups(scores, group_size)
    baseline = (s.sum(dim=1, keepdim=True) - s) / (group_size - 1)
    return (s - baseline).reshape(scores.shape)


REWARD_SCALINGS = ("group", "batch", "none")


def scaled_group_advantages(
    scores: torch.Tensor, group_size: int, scale: str = "group", eps: float = 1e-4
) -> torch.Tensor:
    """GRPO advantages with TRL 1.20's ``scale_rewards``: centre on the group mean, then scale.

    ``A_i = (s_i - mean_group(s)) / (sd + eps)`` where ``sd`` is, by ``scale``:

    * ``group``: the group's std (GRPO, Shao et al. 2024) -- :func:`group_advantages` with TRL's eps;
    * ``batch``: the std of ALL scores in the batch ("Lite PPO", Liu et al. 2025, "Tricks or Traps? A Deep
      Dive into RL for LLM Reasoning"), which keeps the group baseline but does not blow up near-uniform
      groups;
    * ``none``: no scaling, ``A_i = s_i - mean_group`` (Dr. GRPO, Liu et al. 2025: the std divides in a
      question-difficulty bias).

    Stds are unbiased (Bessel), as TRL's ``nanstd``. ``scores``: ``[N * group_size]`` consecutive groups.

    Naive loop::

        sd_all = sqrt(sum((x - mean(scores)) ** 2 for x in scores) / (len(scores) - 1))
        for g in range(N):
            s = scores[g * G:(g + 1) * G]; mu = sum(s) / G
            sd = {"group": sqrt(sum((x - mu) ** 2 for x in s) / (G - 1)), "batch": sd_all}.get(scale)
            adv[g * G + i] = (s[i] - mu) / (sd + eps) if sd is not None else s[i] - mu
    """
    if scale not in REWARD_SCALINGS:
        raise ValueError(f"scale must be one of {'|'.join(REWARD_SCALINGS)}, got {scale!r}")
    if scale == "group":
        return group_advantages(scores, group_size, normalize_std=True, eps=eps)
    s = _groups(scores, group_size)
    adv = (s - s.mean(dim=1, keepdim=True)).reshape(scores.shape)
    if scale == "batch":
        sd = scores.std(unbiased=True) if scores.numel() > 1 else torch.zeros((), dtype=scores.dtype)
        adv = adv / (sd + eps)
    return adv


REWARD_AGGREGATIONS = ("sum_then_normalize", "normalize_then_sum")


def combine_rewards(
    rewards: torch.Tensor,
    weights: torch.Tensor | list[float] | None = None,
    aggregation: str = "sum_then_normalize",
    group_size: int | None = None,
    eps: float = 1e-4,
) -> torch.Tensor:
    """Several rewards per sample into one score: a weighted sum, before or after normalising each.

    Args:
        rewards: ``[N, K]``, column k = reward function / model k for the N samples.
        weights: ``[K]`` (default all 1).
        aggregation: ``sum_then_normalize`` -- ``sum_k w_k r_k``, the raw weighted sum (the algorithm's
            own baseline / scaling comes after, TRL 1.20's default); ``normalize_then_sum`` -- each column
            first standardised, ``(r_k - mean) / (std + eps)``, then weighted and summed, so a reward's
            weight does not depend on its scale (GDPO, "Group reward-Decoupled Normalization Policy
            Optimization", as TRL 1.20's ``normalize_then_sum``).
        group_size: with ``normalize_then_sum``, standardise within consecutive groups of this size
            (GRPO/RLOO prompts); ``None`` standardises over the whole batch (PPO). Stds are unbiased.

    Returns ``[N]``. TRL follows ``normalize_then_sum`` with a batch whitening of the sum when forming
    advantages: that is ``scaled_group_advantages(combined, N, "group")``.

    Naive loop::

        for i in range(N):
            out[i] = sum(w[k] * (z(rewards[:, k])[i] if normalize_then_sum else rewards[i][k]) for k in range(K))
        # z(col): (col - mean) / (std + eps) over col's group (or the whole column)
    """
    if rewards.dim() != 2:
        raise ValueError(f"rewards must be [N, K], got {tuple(rewards.shape)}")
    if aggregation not in REWARD_AGGREGATIONS:
        raise ValueError(f"aggregation must be one of {'|'.join(REWARD_AGGREGATIONS)}, got {aggregation!r}")
    n, k = rewards.shape
    w = torch.ones(k, dtype=rewards.dtype, device=rewards.device) if weights is None else torch.as_tensor(
        weights, dtype=rewards.dtype, device=rewards.device)
    if w.shape != (k,):
        raise ValueError(f"weights must have one entry per reward ({k}), got {tuple(w.shape)}")
    if aggregation == "normalize_then_sum":
        g = n if group_size is None else group_size
        if g < 2:
            raise ValueError("normalize_then_sum needs at least 2 samples per group")
        cols = [group_advantages(rewards[:, j].contiguous(), g, normalize_std=True, eps=eps) for j in range(k)]
        rewards = torch.stack(cols, dim=1)
    return (rewards * w).sum(dim=1)
