"""`rlhf control --algo dqn | ddpg | td3 | sac`: off-policy learning from a replay buffer, in one loop.

Each iteration (one vector-env step):

1. act      before ``learning_starts`` uniformly at random; then dqn: epsilon-greedy on Q (epsilon
            linear from ``exploration_initial_eps`` to ``exploration_final_eps`` over
            ``exploration_fraction`` of the run); ddpg/td3: the deterministic actor plus Gaussian noise
            (``action_noise``); sac: a sample of the squashed-Gaussian policy
2. step     the envs; the real transitions ``(s, a, r, true s', terminated)`` go into the replay buffer
            (a truncated episode bootstraps from its true final observation, see :mod:`rl_core.offpolicy`)
3. update   every ``train_freq`` steps after ``learning_starts``: ``gradient_steps`` minibatches of
            ``minibatch_size`` transitions through :func:`dqn_update`, :func:`deterministic_update`
            (DDPG and TD3) or :func:`sac_update`; target networks by Polyak averaging
4. log      a metrics row every ``log_every`` env steps (means over the updates since the last row)
5. evaluate, checkpoint, signals: :class:`rl_core.control.run.Session`, as in the on-policy loop

The checkpoint holds every network and target network, the optimisers, the temperature, the replay
buffer, the pickled envs and every RNG, so a resumed run is bit-identical to an uninterrupted one.

Methods: DQN (Mnih et al. 2015) and double DQN (van Hasselt et al. 2016); DDPG (Lillicrap et al.
2016); TD3 (Fujimoto et al. 2018); SAC with automatic temperature (Haarnoja et al. 2018).
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from rl_core.control.agents import ContinuousActor, EnsembleMLP, QNetwork, action_spec, observation_dim
from rl_core.control.config import CONTINUOUS_ONLY, DISCRETE_ONLY, ControlConfig
from rl_core.control.replay import ReplayBuffer
from rl_core.control.rollout import Normalizer, RolloutCollector, make_vec_env, policy_fn
from rl_core.control.run import (
    Session,
    new_state,
    nonfinite_guard,
    restore_rngs,
    resume_or_start,
    rng_state,
)
from rl_core.infra.config import UserError
from rl_core.infra.guard import NonFiniteGuard, clip_grad_norm_
from rl_core.offpolicy import (
    clipped_double_q_target,
    deterministic_actor_loss,
    entropy_temperature_loss,
    linear_schedule,
    polyak_update,
    q_learning_target,
    q_regression_loss,
    soft_actor_loss,
    soft_q_target,
    target_policy_smoothing,
    td_target,
)

_METRIC_NAMES = {"policy_loss": "loss/policy", "value_loss": "loss/value", "alpha_loss": "loss/alpha",
                 "q": "value/q", "td_abs": "value/td_abs", "entropy": "policy/entropy", "alpha": "policy/alpha",
                 "grad_norm": "optim/grad_norm"}


def check_action_space(algo: str, spec: dict[str, Any], env_id: str) -> None:
    """One line for an action space the algorithm cannot take."""
    if algo in DISCRETE_ONLY and spec["kind"] != "discrete":
        raise UserError(f"--algo {algo} needs a Discrete action space; {env_id} has Box actions "
                        "(use ddpg, td3 or sac)")
    if algo in CONTINUOUS_ONLY and spec["kind"] != "box":
        raise UserError(f"--algo {algo} needs a Box (continuous) action space; {env_id} has Discrete actions "
                        "(use dqn)")


def build_offpolicy_nets(cfg: ControlConfig, obs_dim: int, spec: dict[str, Any]) -> dict[str, torch.nn.Module]:
    """The networks of one algorithm. ``acting`` is the one the evaluator runs (Q for dqn, the actor else).

    dqn: ``q``, ``q_target``; ddpg: ``actor``, ``actor_target``, one critic; td3: the same with twin
    critics; sac: ``actor`` (squashed Gaussian), twin ``critic``, ``critic_target``. Critics are
    :class:`EnsembleMLP` over ``[s, a]``; targets start as copies.
    """
    hidden = list(cfg.hidden_sizes)
    if cfg.algo == "dqn":
        q = QNetwork(obs_dim, spec["n"], hidden, cfg.activation)
        q_target = QNetwork(obs_dim, spec["n"], hidden, cfg.activation)
        q_target.load_state_dict(q.state_dict())
        return {"acting": q, "q": q, "q_target": q_target}
    n_critics = 1 if cfg.algo == "ddpg" else 2
    kind = "squashed_gaussian" if cfg.algo == "sac" else "deterministic"
    actor = ContinuousActor(obs_dim, spec, hidden, cfg.activation, kind)
    critic = EnsembleMLP(n_critics, [obs_dim + spec["dim"], *hidden, 1], cfg.activation)
    critic_target = EnsembleMLP(n_critics, [obs_dim + spec["dim"], *hidden, 1], cfg.activation)
    critic_target.load_state_dict(critic.state_dict())
    nets: dict[str, torch.nn.Module] = {"acting": actor, "actor": actor, "critic": critic,
                                        "critic_target": critic_target}
    if cfg.algo != "sac":
        actor_target = ContinuousActor(obs_dim, spec, hidden, cfg.activation, kind)
        actor_target.load_state_dict(actor.state_dict())
        nets["actor_target"] = actor_target
    return nets


def _adam(params: list[torch.nn.Parameter], cfg: ControlConfig) -> torch.optim.Adam:
    # fused: one kernel for all parameters (the per-step cost of an off-policy learner is mostly dispatch)
    return torch.optim.Adam(params, lr=cfg.lr, eps=cfg.adam_eps, fused=True)


def train_offpolicy(cfg: ControlConfig, resume: bool = False) -> dict[str, Any]:
    # ---- 0. setup: seeds, envs, networks, optimisers, replay buffer, RNGs (or all of them from a checkpoint)
    out = Path(cfg.output_dir)
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed % 2**32)
    envs = make_vec_env(cfg.env_id, cfg.num_envs, cfg.vectorization)
    spec = action_spec(envs.single_action_space)
    check_action_space(cfg.algo, spec, cfg.env_id)
    obs_dim = observation_dim(envs.single_observation_space)
    eval_envs = make_vec_env(cfg.env_id, cfg.eval_episodes, cfg.vectorization)
    nets = build_offpolicy_nets(cfg, obs_dim, spec)
    acting = nets["acting"]
    optimizers: dict[str, torch.optim.Optimizer] = {}
    if cfg.algo == "dqn":
        optimizers["q"] = _adam(list(nets["q"].parameters()), cfg)
    else:
        optimizers["actor"] = _adam(list(nets["actor"].parameters()), cfg)
        optimizers["critic"] = _adam(list(nets["critic"].parameters()), cfg)
    # SAC's temperature: log alpha is the learned parameter (alpha = exp(log alpha) > 0)
    log_alpha = torch.tensor(math.log(cfg.init_alpha if cfg.sac_alpha is None else max(cfg.sac_alpha, 1e-30)),
                             requires_grad=cfg.algo == "sac" and cfg.sac_alpha is None)
    if log_alpha.requires_grad:
        optimizers["alpha"] = _adam([log_alpha], cfg)
    target_entropy = -float(spec.get("dim", 1)) if cfg.target_entropy is None else cfg.target_entropy
    discrete = spec["kind"] == "discrete"
    buffer = ReplayBuffer(min(cfg.buffer_size, cfg.total_env_steps), obs_dim,
                          () if discrete else (spec["dim"],), torch.int64 if discrete else torch.float32)
    identity = Normalizer(obs_dim, cfg.num_envs, norm_obs=False, norm_reward=False, gamma=cfg.gamma)
    collector = RolloutCollector(envs, spec, identity, seed=cfg.seed)
    gens = {"explore": torch.Generator().manual_seed(cfg.seed),  # actions: random, epsilon, noise, pi
            "replay": torch.Generator().manual_seed(cfg.seed + 1),  # minibatch indices
            "update": torch.Generator().manual_seed(cfg.seed + 2)}  # target smoothing, SAC's samples
    state = {**new_state(cfg), "vector_steps": 0, "sums": {}, "n_updates": 0, "episodes": [[], []]}
    ckpt = resume_or_start(out, resume)
    if ckpt is not None:
        for name, net in nets.items():
            if name != "acting":
                net.load_state_dict(ckpt["nets"][name])
        for name, opt in optimizers.items():
            opt.load_state_dict(ckpt["optimizers"][name])
        with torch.no_grad():
            log_alpha.copy_(ckpt["log_alpha"])
        buffer.load_state_dict(ckpt["replay"])
        collector.load_state_dict(ckpt["collector"])
        restore_rngs(ckpt["rng"], gens)
        state = ckpt["state"]

    def payload() -> dict[str, Any]:
        return {"obs_dim": obs_dim, "action_spec": spec, "agent": acting.state_dict(),
                "nets": {k: v.state_dict() for k, v in nets.items() if k != "acting"},
                "optimizers": {k: v.state_dict() for k, v in optimizers.items()},
                "log_alpha": log_alpha.detach().clone(), "replay": buffer.state_dict(),
                "collector": collector.state_dict(), "rng": rng_state(gens)}

    session = Session(cfg, out, state, eval_envs, lambda: policy_fn(acting, identity), payload,
                      {k: v for k, v in nets.items() if k != "acting"}, resumed=ckpt is not None)
    guard, report_nonfinite = nonfinite_guard(cfg, lambda: collector.nonfinite_steps)
    low, high = (None, None) if discrete else (torch.as_tensor(spec["low"]), torch.as_tensor(spec["high"]))

    t_last = time.perf_counter()
    while session.running:
        # ---- 1. act
        obs = torch.from_numpy(np.asarray(collector.obs, np.float32))
        warmup = state["env_steps"] < cfg.learning_starts
        with torch.no_grad():
            if discrete:
                greedy = nets["q"](obs).argmax(dim=-1)
                eps = 1.0 if warmup else linear_schedule(
                    cfg.exploration_initial_eps, cfg.exploration_final_eps,
                    int(cfg.exploration_fraction * cfg.total_env_steps), state["env_steps"])
                explore = torch.rand(len(obs), generator=gens["explore"]) < eps
                random = torch.randint(0, spec["n"], (len(obs),), generator=gens["explore"])
                actions = torch.where(explore, random, greedy)
                env_actions = actions.numpy()
            else:
                if warmup:
                    actions = torch.rand(len(obs), spec["dim"], generator=gens["explore"]) * 2 - 1
                elif cfg.algo == "sac":
                    actions = nets["actor"].sample(obs, gens["explore"])[0]
                else:
                    noise = cfg.action_noise * torch.randn(len(obs), spec["dim"], generator=gens["explore"])
                    actions = (nets["actor"](obs) + noise).clamp(-1.0, 1.0)
                env_actions = nets["actor"].to_env(actions).numpy()

        # ---- 2. step; the real transitions into the replay buffer
        tr = collector.step(env_actions)
        buffer.add(tr["obs"], actions[torch.from_numpy(tr["valid"])], tr["rewards"], tr["next_obs"],
                   tr["terminated"])
        state["env_steps"] += tr["env_steps"]
        state["vector_steps"] += 1
        state["episodes"][0] += tr["episode_returns"]
        state["episodes"][1] += tr["episode_lengths"]

        # ---- 3. update
        if not warmup and state["vector_steps"] % cfg.train_freq == 0 and len(buffer) > 0:
            for _ in range(cfg.gradient_steps):
                batch = buffer.sample(cfg.minibatch_size or 256, gens["replay"])
                state["grad_steps"] += 1
                if cfg.algo == "dqn":
                    stats = dqn_update(nets, optimizers["q"], batch, cfg)
                    if state["grad_steps"] % cfg.target_update_interval == 0:
                        polyak_update(nets["q_target"].parameters(), nets["q"].parameters(), cfg.tau)
                elif cfg.algo == "sac":
                    stats = sac_update(nets, optimizers, log_alpha, batch, cfg, target_entropy, gens["update"])
                    if state["grad_steps"] % cfg.target_update_interval == 0:
                        polyak_update(nets["critic_target"].parameters(), nets["critic"].parameters(), cfg.tau)
                else:
                    delay = cfg.policy_delay if cfg.algo == "td3" else 1
                    update_actor = state["grad_steps"] % delay == 0
                    stats = deterministic_update(nets, optimizers, batch, cfg, update_actor, low, high,
                                                 gens["update"])
                    if update_actor:
                        polyak_update(nets["critic_target"].parameters(), nets["critic"].parameters(), cfg.tau)
                        polyak_update(nets["actor_target"].parameters(), nets["actor"].parameters(), cfg.tau)
                if all(math.isfinite(stats[k]) for k in ("value_loss", "policy_loss", "grad_norm") if k in stats):
                    guard.ok()
                    for k, v in stats.items():
                        state["sums"][k] = state["sums"].get(k, 0.0) + v
                    state["n_updates"] += 1
                else:
                    report_nonfinite("loss or gradient", f"gradient step {state['grad_steps']} "
                                                         f"(env step {state['env_steps']})")

        # ---- 4. log (a row every log_every env steps), 5. evaluate, checkpoint, signals
        now = time.perf_counter()
        state["train_s"] += now - t_last
        row = None
        if state["env_steps"] >= state["next_log"]:
            while state["next_log"] <= state["env_steps"]:
                state["next_log"] += cfg.log_every
            state["iteration"] += 1
            row = log_row(state, guard, cfg, buffer)
        session.end_iteration(row)
        t_last = time.perf_counter()

    return session.finish([collector.envs])


def log_row(state: dict[str, Any], guard: NonFiniteGuard, cfg: ControlConfig, buffer: ReplayBuffer
            ) -> dict[str, Any]:
    """Means of the update stats since the last row, the episodes that ended, exploration, buffer size."""
    row: dict[str, Any] = {"optim/lr": cfg.lr, "optim/gradient_steps": state["grad_steps"],
                           "replay/size": len(buffer)}
    n = state["n_updates"]
    for k, v in state["sums"].items():
        row[_METRIC_NAMES.get(k, k)] = v / n
    if cfg.algo == "dqn":
        row["policy/epsilon"] = linear_schedule(cfg.exploration_initial_eps, cfg.exploration_final_eps,
                                                int(cfg.exploration_fraction * cfg.total_env_steps),
                                                state["env_steps"])
    returns, lengths = state["episodes"]
    if returns:
        row["train/episode_return"] = float(np.mean(returns))
        row["train/episode_length"] = float(np.mean(lengths))
        row["train/episodes"] = len(returns)
    if guard.skipped:
        row["optim/skipped_updates"], guard.skipped = guard.skipped, 0
    state["sums"], state["n_updates"], state["episodes"] = {}, 0, [[], []]
    return row


# ------------------------------------------------------------------------------ the updates
def _step(optimizer: torch.optim.Optimizer, params: list[torch.Tensor], grads: tuple[torch.Tensor, ...],
          max_grad_norm: float | None, loss: float) -> float | None:
    """Set ``grads`` on ``params``, clip to ``max_grad_norm`` (None: no clipping, and no norm is computed:
    it is a measurable share of a small network's step), step. Returns the pre-clip grad norm (None without
    clipping). A non-finite loss or norm skips the step, so it never reaches the weights."""
    for p, g in zip(params, grads):
        p.grad = g
    norm = None
    finite = math.isfinite(loss)
    if max_grad_norm is not None:
        norm = float(clip_grad_norm_(params, max_grad_norm))
        finite = finite and math.isfinite(norm)
    if finite:
        optimizer.step()
    for p in params:
        p.grad = None
    return norm


def dqn_update(nets: dict[str, torch.nn.Module], optimizer: torch.optim.Optimizer, batch: dict[str, torch.Tensor],
               cfg: ControlConfig) -> dict[str, float]:
    """One DQN step: Huber loss of Q(s, a) against the (double-)Q-learning target of the target network."""
    q, q_target = nets["q"], nets["q_target"]
    with torch.no_grad():
        next_online = q(batch["next_obs"]) if cfg.double_q else None
        targets = q_learning_target(batch["rewards"], q_target(batch["next_obs"]), batch["terminated"], cfg.gamma,
                                    next_q_online=next_online)
    q_taken = q(batch["obs"]).gather(-1, batch["actions"].unsqueeze(-1)).squeeze(-1)
    loss, stats = q_regression_loss(q_taken, targets, "huber")
    params = list(q.parameters())
    norm = _step(optimizer, params, torch.autograd.grad(loss, params), cfg.max_grad_norm, stats["value_loss"])
    if norm is not None:
        stats["grad_norm"] = norm
    return stats


def deterministic_update(nets: dict[str, torch.nn.Module], optimizers: dict[str, torch.optim.Optimizer],
                         batch: dict[str, torch.Tensor], cfg: ControlConfig, update_actor: bool,
                         low: torch.Tensor, high: torch.Tensor, generator: torch.Generator) -> dict[str, float]:
    """DDPG (one critic, no smoothing, actor every step) or TD3 (twin critics and their minimum, target
    policy smoothing, the actor and targets every ``policy_delay`` critic steps). Actions live in [-1, 1]."""
    actor, critic = nets["actor"], nets["critic"]
    obs, next_obs = batch["obs"], batch["next_obs"]
    with torch.no_grad():
        next_actions = nets["actor_target"](next_obs)
        if cfg.algo == "td3":
            noise = cfg.target_policy_noise * torch.randn(next_actions.shape, generator=generator)
            next_actions = target_policy_smoothing(next_actions, noise, cfg.target_noise_clip, -1.0, 1.0)
        next_q = nets["critic_target"](torch.cat([next_obs, next_actions], -1)).squeeze(-1)  # [K, B]
        if len(next_q) == 2:
            targets = clipped_double_q_target(batch["rewards"], next_q[0], next_q[1], batch["terminated"], cfg.gamma)
        else:
            targets = td_target(batch["rewards"], next_q[0], batch["terminated"], cfg.gamma)
    q = critic(torch.cat([obs, batch["actions"]], -1)).squeeze(-1)
    loss, stats = q_regression_loss(q, targets, "mse")
    critic_params = list(critic.parameters())
    norm = _step(optimizers["critic"], critic_params, torch.autograd.grad(loss, critic_params),
                 cfg.max_grad_norm, stats["value_loss"])
    if norm is not None:
        stats["grad_norm"] = norm
    if update_actor:
        q_pi = critic(torch.cat([obs, actor(obs)], -1))[0].squeeze(-1)  # Q1 only (Fujimoto et al. 2018)
        actor_loss, actor_stats = deterministic_actor_loss(q_pi)
        actor_params = list(actor.parameters())
        # gradients of the actor only: the critic is not stepped by the actor's loss
        _step(optimizers["actor"], actor_params, torch.autograd.grad(actor_loss, actor_params), cfg.max_grad_norm,
              actor_stats["policy_loss"])
        stats.update(actor_stats)
    return stats


def sac_update(nets: dict[str, torch.nn.Module], optimizers: dict[str, torch.optim.Optimizer],
               log_alpha: torch.Tensor, batch: dict[str, torch.Tensor], cfg: ControlConfig, target_entropy: float,
               generator: torch.Generator) -> dict[str, float]:
    """One SAC step (Haarnoja et al. 2018): temperature (when learned), twin critics on the soft target,
    then the actor on ``alpha log pi - min Q``."""
    actor, critic = nets["actor"], nets["critic"]
    obs, next_obs = batch["obs"], batch["next_obs"]
    actions_pi, logprobs_pi = actor.sample(obs, generator)
    stats: dict[str, float] = {}
    if log_alpha.requires_grad:
        alpha_loss, alpha_stats = entropy_temperature_loss(log_alpha, logprobs_pi, target_entropy)
        _step(optimizers["alpha"], [log_alpha], torch.autograd.grad(alpha_loss, [log_alpha]), None,
              alpha_stats["alpha_loss"])
        stats.update(alpha_stats)
    alpha = log_alpha.detach().exp()
    with torch.no_grad():
        next_actions, next_logprobs = actor.sample(next_obs, generator)
        next_q = nets["critic_target"](torch.cat([next_obs, next_actions], -1)).squeeze(-1)
        targets = soft_q_target(batch["rewards"], next_q[0], next_q[1], next_logprobs, batch["terminated"],
                                cfg.gamma, alpha)
    q = critic(torch.cat([obs, batch["actions"]], -1)).squeeze(-1)
    loss, critic_stats = q_regression_loss(q, targets, "mse")
    critic_params = list(critic.parameters())
    stats.update(critic_stats)
    norm = _step(optimizers["critic"], critic_params, torch.autograd.grad(loss, critic_params),
                 cfg.max_grad_norm, stats["value_loss"])
    if norm is not None:
        stats["grad_norm"] = norm
    q_pi = critic(torch.cat([obs, actions_pi], -1)).squeeze(-1)
    actor_loss, actor_stats = soft_actor_loss(q_pi[0], q_pi[1], logprobs_pi, alpha)
    actor_params = list(actor.parameters())
    _step(optimizers["actor"], actor_params, torch.autograd.grad(actor_loss, actor_params), cfg.max_grad_norm,
          actor_stats["policy_loss"])
    stats.update(actor_stats)
    if "alpha" not in stats:
        stats["alpha"] = float(alpha)
    return stats
