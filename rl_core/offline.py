"""Offline RL losses: behaviour cloning, IQL's expectile value loss and advantage-weighted policy
extraction, and CQL's conservative penalty.

Every function is pure and returns ``(loss, stats)`` with detached float stats (or, for
:func:`advantage_weights`, the weights). Shapes: a batch of B transitions from a fixed data set;
``logprobs`` ``[B]`` (log pi(a|s) of the data set's actions under the policy being trained),
``advantages`` ``[B]``, ``q_values`` ``[B, A]`` (all actions), ``actions`` ``[B]`` (int64).
TD targets and the regression of Q onto them are :mod:`rl_core.offpolicy`'s (one place per concept).

The three methods (the offline data set D was collected by some behaviour policy pi_beta):

* **BC**: maximum likelihood of D's actions, ``min -E_D[log pi(a|s)]``.
* **IQL** (Kostrikov et al. 2022): never queries Q at actions outside D. V is fitted to an upper
  expectile of Q(s, a) over D's actions (eq. 5), Q to ``r + gamma V(s')`` (eq. 6), and the policy is
  extracted by advantage-weighted regression (eq. 7; Peng et al. 2019, eq. 10):
  ``max E_D[exp(inverse_temperature * (Q(s,a) - V(s))) log pi(a|s)]``.
* **CQL** (Kumar et al. 2020): Q-learning plus ``cql_alpha * E_s[logsumexp_a Q(s,a) - E_D Q(s,a)]``
  (the CQL(H) regulariser, eq. 4), which pushes Q down on all actions and up on D's, so that the
  greedy policy stays where the data are.
"""

from __future__ import annotations

import torch

__all__ = ["bc_loss", "expectile_loss", "advantage_weights", "awr_loss", "cql_penalty"]


def _f(x: torch.Tensor) -> float:
    return float(x.detach())


def bc_loss(logprobs: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
    """Behaviour cloning: the negative log-likelihood ``-mean(logprobs)`` of the data set's actions
    (Pomerleau 1991). Stats: ``policy_loss``."""
    loss = -logprobs.mean()
    return loss, {"policy_loss": _f(loss)}


def expectile_loss(q_values: torch.Tensor, values: torch.Tensor, expectile: float
                   ) -> tuple[torch.Tensor, dict[str, float]]:
    """IQL's value loss (Kostrikov et al. 2022, eq. 5): ``mean(|tau - 1(u < 0)| u^2)`` with
    ``u = Q(s, a) - V(s)`` and ``tau = expectile``. ``tau = 0.5`` is half the squared error (V -> the
    mean of Q over the data's actions); ``tau -> 1`` approaches max over the data's actions.

    ``q_values`` (the target Q at the data's actions, ``[B]``) are constants; ``values`` ``[B]`` are
    V(s), differentiated. Naive loop::

        for i in range(B):
            u = q[i] - v[i]
            loss += (tau if u >= 0 else 1 - tau) * u * u / B

    Stats: ``value_loss``, ``values`` (mean V), ``above_frac`` (fraction of Q above V).
    """
    if not 0.0 < expectile < 1.0:
        raise ValueError(f"expectile must be in (0, 1), got {expectile}")
    u = q_values.detach() - values
    weight = torch.where(u < 0, 1.0 - expectile, expectile)
    loss = (weight * u * u).mean()
    with torch.no_grad():
        stats = {"value_loss": _f(loss), "values": _f(values.mean()), "above_frac": _f((u > 0).float().mean())}
    return loss, stats


def advantage_weights(advantages: torch.Tensor, inverse_temperature: float, max_weight: float = 100.0
                      ) -> torch.Tensor:
    """``min(exp(inverse_temperature * A), max_weight)``, detached (IQL eq. 7; Peng et al. 2019 clip the
    weights the same way). ``inverse_temperature = 0`` gives weights 1: behaviour cloning."""
    with torch.no_grad():
        return torch.exp(inverse_temperature * advantages.detach()).clamp(max=max_weight)


def awr_loss(logprobs: torch.Tensor, advantages: torch.Tensor, inverse_temperature: float,
             max_weight: float = 100.0) -> tuple[torch.Tensor, dict[str, float]]:
    """Advantage-weighted regression of the policy onto the data set's actions:
    ``-mean(w * logprobs)``, ``w = advantage_weights(advantages)`` (constants).

    Stats: ``policy_loss``, ``weight_mean``, ``weight_clipfrac`` (fraction of weights at the cap).
    """
    w = advantage_weights(advantages, inverse_temperature, max_weight)
    loss = -(w * logprobs).mean()
    return loss, {"policy_loss": _f(loss), "weight_mean": _f(w.mean()),
                  "weight_clipfrac": _f((w >= max_weight).float().mean())}


def cql_penalty(q_values: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
    """CQL(H)'s regulariser for discrete actions (Kumar et al. 2020, eq. 4):
    ``mean_s(logsumexp_a Q(s, a) - Q(s, a_data))``, always >= 0 (logsumexp >= max >= the data action).

    ``q_values`` ``[B, A]`` (differentiated), ``actions`` ``[B]``. The caller adds
    ``cql_alpha * penalty`` to the TD loss. Naive loop::

        for i in range(B):
            penalty += (log(sum(exp(q[i, a]) for a in range(A))) - q[i, actions[i]]) / B

    Stats: ``cql_penalty``, ``q_data`` (mean Q at the data's actions), ``q_logsumexp``.
    """
    lse = torch.logsumexp(q_values, dim=-1)
    q_data = q_values.gather(-1, actions.long().unsqueeze(-1)).squeeze(-1)
    penalty = (lse - q_data).mean()
    with torch.no_grad():
        stats = {"cql_penalty": _f(penalty), "q_data": _f(q_data.mean()), "q_logsumexp": _f(lse.mean())}
    return penalty, stats
