"""`rlhf control`: REINFORCE, REINFORCE with a baseline, A2C, PPO (clip), PPO (adaptive KL penalty),
TRPO and the natural policy gradient on a Gymnasium environment, in one on-policy loop built on the
shared core; DQN, DDPG, TD3 and SAC run the replay loop of :mod:`rl_core.control.offpolicy_train`.

Each on-policy iteration:

1. rollout        ``n_steps`` steps of ``num_envs`` envs -> ``[N, T]`` tensors (rollout.py handles
                  Gymnasium's autoreset: no transition crosses an episode boundary)
2. schedules      learning rate and clip range for this update (constant or linear to 0)
3. advantages     reinforce: reward-to-go G_t; reinforce_baseline: G_t - V(s_t); the others: GAE
4. update         :func:`rl_core.ppo.ppo_update` (loss_kind pg / clip / kl_penalty), or for trpo/npg
                  :func:`rl_core.trust_region.trust_region_update` and Adam steps on the critic
5. KL coefficient ppo_kl: beta halved/doubled around target_kl (:func:`ppo_penalty_coef_update`)
6. log            metrics.jsonl (+ TensorBoard), the progress bar
7. evaluate       every ``eval_every`` env steps, deterministic episodes on a separate env
8. checkpoint     every ``checkpoint_every`` env steps, everything needed to resume bit-for-bit

Outputs in ``output_dir``: metrics.jsonl, checkpoints/step-N/ (periodic, resumable; the shared
checkpoint layer of :mod:`rl_core.infra.checkpoint`), checkpoint.pt (final), learning_curve.png, summary.json.

Resume (``resume=True``) continues from the newest checkpoints/step-N that matches its manifest
(size and checksum of its files, written last; a damaged one is reported and passed over);
SIGINT/SIGTERM checkpoint after the current update and stop (exit 130/143). The checkpoint holds the
agent, the optimiser, the normaliser, the pickled training envs and every RNG (action sampling,
minibatch shuffles, torch/numpy globals), and evaluation episodes are seeded by their index, so a
resumed run writes the same metrics.jsonl and summary as an uninterrupted one -- bit for bit, except
the wall-clock fields (``time/*``, ``*_s``), which measure this machine.

Time: ``train_s`` is rollouts + updates + logging, ``eval_s`` evaluations (kept apart so that
"seconds to solve" does not depend on how often one evaluates); checkpoint writes are in neither.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from rl_core.advantages import gae, reward_to_go
from rl_core.control.agents import ActorCritic, action_spec, observation_dim
from rl_core.control.config import TRUST_REGION, ControlConfig
from rl_core.control.offpolicy_train import build_offpolicy_nets, train_offpolicy
from rl_core.control.rollout import Normalizer, RolloutCollector, evaluate_episodes, make_vec_env, policy_fn
from rl_core.control.run import (
    EVAL_SEED_OFFSET,
    Session,
    find_checkpoint,
    flush_denormals,
    load_checkpoint,
    new_state,
    nonfinite_guard,
    resume_or_start,
    restore_rngs,
    rng_state,
)
from rl_core.infra.config import UserError
from rl_core.infra.guard import clip_grad_norm_
from rl_core.infra.runs import SUMMARY_FILE, write_json
from rl_core.kl import kl_estimate, ppo_penalty_coef_update
from rl_core.losses import value_loss
from rl_core.masked import explained_variance, masked_whiten
from rl_core.ppo import ppo_update
from rl_core.trust_region import trust_region_update

_LOSS_KIND = {"reinforce": "pg", "reinforce_baseline": "pg", "a2c": "pg", "ppo": "clip", "ppo_kl": "kl_penalty"}


def train_control(cfg: ControlConfig, resume: bool = False) -> dict[str, Any]:
    """Train (or, with ``cfg.eval_only``, evaluate) an agent; return the summary dict. Off-policy
    algorithms (dqn, ddpg, td3, sac) run the replay loop of :mod:`rl_core.control.offpolicy_train`."""
    torch.set_num_threads(cfg.torch_threads)  # after the CLI's default: tiny MLPs want 1 thread
    Path(cfg.output_dir).mkdir(parents=True, exist_ok=True)
    if cfg.eval_only:
        return evaluate_checkpoint(cfg)
    with flush_denormals():  # Adam's decayed moments must not take the subnormal slow path
        if cfg.is_off_policy:
            return train_offpolicy(cfg, resume)
        return train_onpolicy(cfg, resume)


def train_onpolicy(cfg: ControlConfig, resume: bool = False) -> dict[str, Any]:
    """REINFORCE, A2C, PPO, PPO-KL, TRPO and NPG: rollout, advantages, update, log, evaluate, checkpoint."""
    # ---- 0. setup: seeds, envs, agent, optimiser, normaliser, RNGs (or all of them from a checkpoint)
    out = Path(cfg.output_dir)
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed % 2**32)
    envs = make_vec_env(cfg.env_id, cfg.num_envs, cfg.vectorization)
    spec = action_spec(envs.single_action_space)
    obs_dim = observation_dim(envs.single_observation_space)
    eval_envs = make_vec_env(cfg.env_id, cfg.eval_episodes, cfg.vectorization)
    agent = build_agent(cfg, obs_dim, spec)
    params = list(agent.parameters())
    trust_region = cfg.algo in TRUST_REGION
    # fused Adam: one kernel for all parameters instead of a Python loop over them (~0.3 ms a step).
    # trpo/npg: Adam trains the critic only; the policy moves by the natural step.
    optimizer = torch.optim.Adam(list(agent.critic.parameters()) if trust_region else params,
                                 lr=(cfg.critic_lr or cfg.lr) if trust_region else cfg.lr, eps=cfg.adam_eps, fused=True)
    normalizer = Normalizer(obs_dim, cfg.num_envs, norm_obs=cfg.norm_obs, norm_reward=cfg.norm_reward,
                            gamma=cfg.gamma, clip_obs=cfg.clip_obs, clip_reward=cfg.clip_reward)
    collector = RolloutCollector(envs, spec, normalizer, seed=cfg.seed)
    gens = {"sample": torch.Generator().manual_seed(cfg.seed),  # action sampling
            "shuffle": torch.Generator().manual_seed(cfg.seed + 1)}  # minibatch shuffles
    state = new_state(cfg)
    ckpt = resume_or_start(out, resume)
    if ckpt is not None:
        agent.load_state_dict(ckpt["agent"])
        optimizer.load_state_dict(ckpt["optimizer"])
        normalizer.load_state_dict(ckpt["normalizer"])
        collector.load_state_dict(ckpt["collector"])
        restore_rngs(ckpt["rng"], gens)
        state = ckpt["state"]

    def payload() -> dict[str, Any]:
        return {"obs_dim": obs_dim, "action_spec": spec, "agent": agent.state_dict(),
                "optimizer": optimizer.state_dict(), "normalizer": normalizer.state_dict(),
                "collector": collector.state_dict(), "rng": rng_state(gens)}

    session = Session(cfg, out, state, eval_envs, lambda: policy_fn(agent, normalizer), payload,
                      {"agent": agent}, resumed=ckpt is not None)
    guard, report_nonfinite = nonfinite_guard(cfg, lambda: collector.nonfinite_steps, "minibatch update")

    def where() -> str:
        return f"update {state['iteration'] + 1} (env step {state['env_steps']})"

    def clip_grad_norm(params: list[torch.nn.Parameter], max_norm: float) -> float:
        # the non-finite guard: a NaN/inf loss or gradient never reaches the weights (Adam skips grad-less params)
        norm = float(clip_grad_norm_(params, max_norm))
        if math.isfinite(norm):
            guard.ok()
        else:
            report_nonfinite(f"loss or gradient (grad norm {norm})", where())
            for p in params:
                p.grad = None
        return norm

    t_last = time.perf_counter()
    while session.running:
        # ---- 1. rollout: [N, T] tensors; mask = real transitions (env_steps counts only those)
        rollout = collector.collect(agent, cfg.n_steps, gens["sample"])
        env_steps = state["env_steps"] + rollout["env_steps"]

        # ---- 2. schedules: SB3's convention, progress measured after this rollout
        remaining = max(0.0, 1.0 - env_steps / cfg.total_env_steps)
        lr = cfg.lr * (remaining if cfg.lr_schedule == "linear" else 1.0)
        clip_eps = cfg.clip_eps * (remaining if cfg.clip_schedule == "linear" else 1.0)

        # ---- 3. returns and advantages
        advantages, returns, mask = returns_and_advantages(cfg, rollout)
        keep = mask.reshape(-1)
        batch = {
            "obs": rollout["obs"].flatten(0, 1)[keep],
            "actions": rollout["actions"].flatten(0, 1)[keep],
            "old_logprobs": rollout["logprobs"].reshape(-1)[keep],
            "advantages": advantages.reshape(-1)[keep],
            "returns": returns.reshape(-1)[keep],
        }
        if cfg.has_critic:
            batch["old_values"] = rollout["values"].reshape(-1)[keep]

        # ---- 4. policy (and value) update on the shared core
        n_rows = int(keep.sum())
        stats: dict[str, float] = {}
        if n_rows > 0 and trust_region:
            stats = trust_region_step(cfg, agent, batch, optimizer, lr, gens["shuffle"], clip_grad_norm)
            if not math.isfinite(stats["grad_norm"]):  # the policy was left unchanged
                report_nonfinite("policy gradient", where())
        elif n_rows > 0:  # (plain REINFORCE: a rollout in which no episode finished has nothing to learn)
            stats = ppo_update(
                lambda mb: agent.evaluate(mb["obs"], mb["actions"]), batch, optimizer, params,
                n_epochs=cfg.n_epochs, minibatch_size=cfg.minibatch_size or n_rows, clip_eps=clip_eps,
                vf_coef=cfg.vf_coef, ent_coef=cfg.ent_coef, max_grad_norm=cfg.max_grad_norm,
                value_clip_eps=cfg.value_clip_eps, target_kl=cfg.target_kl if cfg.algo == "ppo" else None,
                loss_kind=_LOSS_KIND[cfg.algo], old_kl_coef=state["kl_coef"],
                normalize_advantages=cfg.normalize_advantages, lr=lr, generator=gens["shuffle"],
                clip_grad_norm=clip_grad_norm,
            )

        # ---- 5. ppo_kl: adapt the penalty from the KL of the updated policy (PPO paper, sec. 4)
        if cfg.algo == "ppo_kl" and n_rows > 0:
            with torch.no_grad():
                new_logprobs, _, _ = agent.evaluate(batch["obs"], batch["actions"])
                # samples come from pi_old, so KL(pi_old || pi) is kl_estimate with pi_old as "policy"
                kl = float(kl_estimate(batch["old_logprobs"], new_logprobs, "k3").mean())
            stats["kl_final"] = kl
            stats["kl_coef"] = state["kl_coef"]
            state["kl_coef"] = ppo_penalty_coef_update(state["kl_coef"], kl, cfg.penalty_target_kl)

        # ---- 6. log, 7. evaluate, 8. checkpoint (Session.end_iteration)
        now = time.perf_counter()
        state["train_s"] += now - t_last
        state["env_steps"], state["iteration"] = env_steps, state["iteration"] + 1
        row = train_metrics(stats, rollout, lr, clip_eps, cfg)
        if guard.skipped:
            row["optim/skipped_minibatches"], guard.skipped = guard.skipped, 0
        row["time/fps"] = rollout["env_steps"] / max(now - t_last, 1e-9)
        session.end_iteration(row)
        t_last = time.perf_counter()

    # ---- 9. finish: last evaluation, final checkpoint, learning curve, summary
    return session.finish([collector.envs])


def trust_region_step(cfg: ControlConfig, agent: ActorCritic, batch: dict[str, torch.Tensor],
                      critic_optimizer: torch.optim.Optimizer, lr: float, generator: torch.Generator,
                      clip_grad_norm: Callable[[list[torch.nn.Parameter], float], float]) -> dict[str, float]:
    """TRPO / NPG on one rollout: the natural step of the policy on the whole batch
    (:func:`rl_core.trust_region.trust_region_update`), then ``n_epochs`` passes of Adam minibatch steps
    on the critic's value loss (as sb3-contrib's TRPO)."""
    adv = batch["advantages"]
    if cfg.normalize_advantages:
        adv = masked_whiten(adv)
    old = agent.distribution(batch["obs"])  # the rollout's policy: these params produced old_logprobs
    policy_params = list(agent.actor.parameters()) + ([agent.log_std] if agent.kind == "box" else [])
    stats = trust_region_update(lambda: agent.logprobs_and_kl(batch["obs"], batch["actions"], old),
                                batch["old_logprobs"], adv, policy_params,
                                max_kl=cfg.max_kl, kind=cfg.algo, cg_iters=cfg.cg_iters, cg_damping=cfg.cg_damping,
                                line_search_shrink=cfg.line_search_shrink,
                                line_search_max_iter=cfg.line_search_max_iter)
    with torch.no_grad():
        stats["entropy"] = float(agent.evaluate(batch["obs"], batch["actions"])[1].mean())
    critic_params = list(agent.critic.parameters())
    for group in critic_optimizer.param_groups:
        group["lr"] = (cfg.critic_lr or cfg.lr) * (lr / cfg.lr)
    n = len(adv)
    size = cfg.minibatch_size or n
    value_losses = []
    for _ in range(cfg.n_epochs):
        perm = torch.randperm(n, generator=generator)
        for start in range(0, n, size):
            idx = perm[start:start + size]
            loss, vstats = value_loss(agent.value(batch["obs"][idx]), batch["returns"][idx])
            critic_optimizer.zero_grad(set_to_none=True)
            loss.backward()
            clip_grad_norm(critic_params, cfg.max_grad_norm or math.inf)
            critic_optimizer.step()
            value_losses.append(vstats["value_loss"])
    stats["value_loss"] = float(np.mean(value_losses))
    stats["explained_variance"] = float(explained_variance(batch["old_values"], batch["returns"]))
    return stats


# ------------------------------------------------------------------------------- phase 3
def returns_and_advantages(cfg: ControlConfig, ro: dict[str, Any]
                           ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(advantages, returns, mask)``, all ``[N, T]``; ``mask`` selects the rows trained on.

    * reinforce: ``A_t = G_t`` (reward-to-go; Williams 1992; Sutton and Barto 2018, eq. 13.8). With no critic the return of an
      episode still running at the end of the window is unknown, so those steps are left out (mask
      0) rather than guessed; a time-limit truncation ends the episode like a termination.
    * reinforce_baseline: ``A_t = G_t - V(s_t)`` (sec. 2.5), G_t the reward-to-go bootstrapped with
      V(true s_{t+1}) where the episode was cut rather than ended (time limit, end of window):
      ``r_t + gamma * V(s_{t+1})`` at a truncated step, ``last = V(s_T)`` at the window's end. (This
      equals GAE with lam = 1; V is trained on G_t.)
    * a2c, ppo, ppo_kl: GAE(gamma, lam) (Schulman et al. 2016, eq. 16); returns = A + V.
    """
    rewards, values, next_values = ro["rewards"], ro["values"], ro["next_values"]
    terminated, truncated, done, mask = ro["terminated"], ro["truncated"], ro["done"], ro["mask"]
    if cfg.algo == "reinforce":
        returns = reward_to_go(rewards, cfg.gamma, done)
        # steps after the last episode end of each env's window have no complete return
        t = torch.arange(rewards.shape[1]).expand_as(rewards)
        last_end = torch.where(done, t, torch.full_like(t, -1)).amax(dim=1, keepdim=True)
        mask = mask & (t <= last_end)
        returns = torch.where(mask, returns, torch.zeros_like(returns))
        return returns, returns, mask
    if cfg.algo == "reinforce_baseline":
        cut = truncated & ~terminated
        bootstrapped = rewards + cfg.gamma * torch.where(cut, next_values, torch.zeros_like(next_values))
        returns = reward_to_go(bootstrapped, cfg.gamma, done, last=next_values[:, -1])
        return returns - values, returns, mask
    advantages, returns = gae(rewards, values, next_values, terminated, done, cfg.gamma, cfg.lam, mask=mask)
    return advantages, returns, mask


# ------------------------------------------------------------------------------- helpers
def build_agent(cfg: ControlConfig, obs_dim: int, spec: dict[str, Any]) -> ActorCritic:
    return ActorCritic(obs_dim, spec, list(cfg.hidden_sizes), cfg.activation, cfg.ortho_init, cfg.log_std_init,
                       critic=cfg.has_critic)


def train_metrics(stats: dict[str, float], ro: dict[str, Any], lr: float, clip_eps: float,
                  cfg: ControlConfig) -> dict[str, Any]:
    """One metrics row per update; names follow the TRL vocabulary of DESIGN.md."""
    names = {"policy_loss": "loss/policy", "value_loss": "loss/value", "loss": "loss/total",
             "entropy": "policy/entropy", "approx_kl": "policy/approxkl", "clipfrac": "policy/clipfrac",
             "ratio": "policy/ratio", "explained_variance": "value/explained_variance",
             "value_clipfrac": "value/clipfrac", "grad_norm": "optim/grad_norm",
             "n_minibatches": "optim/n_minibatches", "early_stopped": "optim/early_stopped",
             "kl_final": "policy/kl_final", "kl_coef": "policy/kl_coef"}
    row: dict[str, Any] = {"env_steps": None, "optim/lr": lr}
    if cfg.algo in ("ppo", "ppo_kl"):
        row["optim/clip_eps"] = clip_eps
    row.update({names.get(k, k): v for k, v in stats.items()})
    if ro["episode_returns"]:
        row["train/episode_return"] = float(np.mean(ro["episode_returns"]))
        row["train/episode_length"] = float(np.mean(ro["episode_lengths"]))
        row["train/episodes"] = len(ro["episode_returns"])
    row.pop("env_steps")
    return row


def evaluate_checkpoint(cfg: ControlConfig) -> dict[str, Any]:
    """eval_only: load ``cfg.checkpoint`` (a state file, a checkpoint directory, or a run directory's
    checkpoint.pt / newest periodic checkpoint), run ``eval_episodes`` deterministic episodes, write summary.json."""
    src = find_checkpoint(Path(cfg.checkpoint or ""))
    if src is None:
        raise UserError(f"checkpoint not found: {cfg.checkpoint}")
    ckpt = load_checkpoint(src)
    saved = ControlConfig(**{**ckpt["config"], "eval_only": False, "checkpoint": None})
    if saved.env_id != cfg.env_id:
        raise UserError(f"checkpoint {src} was trained on {saved.env_id}, not env_id={cfg.env_id}")
    torch.manual_seed(cfg.seed)
    if saved.is_off_policy:
        agent = build_offpolicy_nets(saved, ckpt["obs_dim"], ckpt["action_spec"])["acting"]
    else:
        agent = build_agent(saved, ckpt["obs_dim"], ckpt["action_spec"])
    agent.load_state_dict(ckpt["agent"])
    normalizer = Normalizer(ckpt["obs_dim"], saved.num_envs, norm_obs=saved.norm_obs,
                            norm_reward=saved.norm_reward, gamma=saved.gamma, clip_obs=saved.clip_obs,
                            clip_reward=saved.clip_reward)
    if "normalizer" in ckpt:  # (off-policy agents see raw observations)
        normalizer.load_state_dict(ckpt["normalizer"])
    eval_envs = make_vec_env(cfg.env_id, cfg.eval_episodes, cfg.vectorization)
    t0 = time.perf_counter()
    returns, lengths = evaluate_episodes(policy_fn(agent, normalizer), eval_envs, seed=cfg.seed + EVAL_SEED_OFFSET)
    eval_envs.close()
    summary = {
        "mode": "eval_only", "checkpoint": str(src), "env_id": cfg.env_id, "algo": saved.algo,
        "trained_env_steps": ckpt["state"]["env_steps"], "episodes": len(returns),
        "eval_mean_return": float(np.mean(returns)), "eval_std_return": float(np.std(returns)),
        "eval_mean_length": float(np.mean(lengths)), "returns": returns, "lengths": lengths,
        "eval_s": time.perf_counter() - t0,
    }
    write_json(Path(cfg.output_dir) / SUMMARY_FILE, summary)
    print(f"eval_only: {len(returns)} episodes, mean return {summary['eval_mean_return']:.2f} "
          f"+- {summary['eval_std_return']:.2f}", file=sys.stderr)
    return summary
