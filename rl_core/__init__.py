"""rl_core: the reinforcement-learning core shared by the Gymnasium agents and the RLHF stages.

The one vocabulary
==================

Every module in this repository uses these names, with these meanings, and no synonyms.

Shapes. Time is always the LAST axis. Per-step tensors are ``[B, T]`` (B rows -- environments or
sequences -- by T steps or tokens); every function also accepts ``[T]``. Per-row tensors are ``[B]``.

Tensors
-------
``logprobs``      log pi_theta(a_t | s_t) of the taken actions/tokens under the CURRENT policy.
``old_logprobs``  the same under the policy that collected the rollout (pi_old); PPO's ratio is
                  ``exp(logprobs - old_logprobs)``.
``ref_logprobs``  the same under the frozen reference model (RLHF's KL anchor).
``values``        V(s_t) under the current critic.
``old_values``    V(s_t) recorded at rollout time (value clipping, explained variance).
``returns``       value targets, e.g. GAE's ``advantages + values`` or a reward-to-go.
``advantages``    A_t, the weight of grad log pi in the policy gradient (baseline subtracted).
``rewards``       per-step rewards r_t ``[B, T]`` (in RLHF: the KL penalty plus the score on the
                  last token, see ``kl_shaped_rewards``).
``scores``        per-sequence scalar rewards ``[B]`` (reward model, judge, verifier), before shaping.
``mask``          ``[B, T]`` (or ``[B]``), 1 on real steps (response tokens / valid actions), 0 on
                  padding; ``None`` everywhere means "all real". Masked elements never contribute to a
                  mean and hold 0 in outputs.
``entropy``       per-step policy entropy H(pi(. | s_t)).

Episode ends (per step t, bool or 0/1):
``terminated``    s_{t+1} is terminal: its value is 0, NO bootstrap.
``truncated``     the episode was cut (time limit) though s_{t+1} is not terminal: bootstrap from
                  V(s_{t+1}) of the true final observation.
``done``          ``terminated or truncated``: the episode ended after step t; CUT the return /
                  lambda-trace (step t+1 belongs to another episode).
``next_values``   V(s_{t+1}) of the true next observation (the bootstrap value at truncations and at
                  the end of the rollout).

Scalars
-------
``gamma``           discount.                 ``lam``        GAE lambda.
``clip_eps``        PPO ratio clip epsilon.   ``value_clip_eps``  value-prediction clip around old_values.
``kl_coef``         coefficient of a KL penalty (RLHF reward shaping, or PPO's KL-penalty variant).
``ent_coef``        entropy-bonus coefficient.  ``vf_coef``  value-loss coefficient.
``target_kl``       KL(pi_old || pi) at which a PPO update stops early (or the adaptive-KL target).
``beta``            DPO's inverse temperature -- used by DPO ONLY, never for a KL coefficient.

Stats
-----
Losses return ``(loss, stats)``; stats are detached python floats named ``policy_loss``,
``value_loss``, ``entropy``, ``approx_kl``, ``clipfrac``, ``ratio``, ``value_clipfrac``,
``explained_variance``, ``grad_norm``, ``kl``, ``non_score_reward``, ``scores``.

Modules
-------
``masked``      masked_sum / masked_mean / masked_var / masked_whiten / explained_variance
``advantages``  reward_to_go, gae, group_advantages (GRPO), leave_one_out_advantages (RLOO),
                scaled_group_advantages (scale_rewards group|batch|none), combine_rewards (several rewards)
``kl``          kl_estimate (k1/k2/k3), categorical_kl / diag_gaussian_kl (exact KL of distributions),
                kl_loss_terms / kl_loss (KL in the loss, optionally importance-corrected), kl_shaped_rewards,
                Fixed/AdaptiveKLController, ppo_penalty_coef_update
``losses``      policy_gradient_loss, ppo_clip_loss, ppo_kl_penalty_loss, value_loss, entropy_loss,
                grpo_loss, aggregate_token_loss (grpo|dapo|dr_grpo|bnpo)
``preference``  bradley_terry_loss, dpo_loss, cpo_loss, simpo_loss, orpo_loss, kto_loss
``ppo``         ppo_update
``trust_region`` conjugate_gradient, fisher_vector_product, natural_step, backtracking_line_search,
                trust_region_update (NPG / TRPO)
``offpolicy``   td_target, q_learning_target (DQN / double DQN), clipped_double_q_target (TD3),
                soft_q_target (SAC), q_regression_loss, deterministic_actor_loss, soft_actor_loss,
                entropy_temperature_loss, polyak_update, linear_schedule
``tabular``     bellman_expectation_backup, bellman_optimality_backup, policy_evaluation, evaluate_exact,
                policy_iteration, value_iteration, greedy_policy
``offline``     bc_loss, expectile_loss, advantage_weights, awr_loss (IQL's extraction), cql_penalty

Beside the math: ``rl_core.infra`` is the plumbing both applications share (typed configs, run
directories, checkpoints, the non-finite guard) and ``rl_core.control`` the Gymnasium application
(on-policy, off-policy, tabular and offline agents). The language-model application is ``rlhf``.

This package only re-exports, lazily: ``import rl_core`` imports nothing heavy (not even torch);
the math modules import torch only, and never transformers, gymnasium or rlhf.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

_EXPORTS = {
    "masked_sum": "rl_core.masked",
    "masked_mean": "rl_core.masked",
    "masked_var": "rl_core.masked",
    "masked_whiten": "rl_core.masked",
    "explained_variance": "rl_core.masked",
    "reward_to_go": "rl_core.advantages",
    "gae": "rl_core.advantages",
    "group_advantages": "rl_core.advantages",
    "leave_one_out_advantages": "rl_core.advantages",
    "scaled_group_advantages": "rl_core.advantages",
    "combine_rewards": "rl_core.advantages",
    "kl_estimate": "rl_core.kl",
    "kl_shaped_rewards": "rl_core.kl",
    "kl_loss_terms": "rl_core.kl",
    "kl_loss": "rl_core.kl",
    "FixedKLController": "rl_core.kl",
    "AdaptiveKLController": "rl_core.kl",
    "ppo_penalty_coef_update": "rl_core.kl",
    "policy_gradient_loss": "rl_core.losses",
    "ppo_clip_loss": "rl_core.losses",
    "ppo_kl_penalty_loss": "rl_core.losses",
    "value_loss": "rl_core.losses",
    "entropy_loss": "rl_core.losses",
    "grpo_loss": "rl_core.losses",
    "aggregate_token_loss": "rl_core.losses",
    "ppo_update": "rl_core.ppo",
}

__all__ = sorted(_EXPORTS)

if TYPE_CHECKING:  # for static analysers only; at runtime the names load on first access
    from rl_core.advantages import gae, group_advantages, leave_one_out_advantages, reward_to_go
    from rl_core.kl import (
        AdaptiveKLController,
        FixedKLController,
        kl_estimate,
        kl_shaped_rewards,
        ppo_penalty_coef_update,
    )
    from rl_core.losses import (
        entropy_loss,
        policy_gradient_loss,
        ppo_clip_loss,
        ppo_kl_penalty_loss,
        value_loss,
    )
    from rl_core.masked import explained_variance, masked_mean, masked_sum, masked_var, masked_whiten
    from rl_core.ppo import ppo_update


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'rl_core' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
