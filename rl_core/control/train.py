"""`rlhf control`: REINFORCE, REINFORCE with a baseline, A2C, PPO (clip) and PPO (adaptive KL
penalty) on a Gymnasium environment, in one loop built on the shared core.

Each iteration (seed notes sec. 2.3-2.6 and 2.10):

1. rollout        ``n_steps`` steps of ``num_envs`` envs -> ``[N, T]`` tensors (rollout.py handles
                  Gymnasium's autoreset: no transition crosses an episode boundary)
2. schedules      learning rate and clip range for this update (constant or linear to 0)
3. advantages     reinforce: reward-to-go G_t; reinforce_baseline: G_t - V(s_t); a2c/ppo/ppo_kl: GAE
4. update         :func:`rl_core.ppo.ppo_update` (loss_kind pg / clip / kl_penalty)
5. KL coefficient ppo_kl: beta halved/doubled around target_kl (:func:`ppo_penalty_coef_update`)
6. log            metrics.jsonl (+ TensorBoard), the progress bar
7. evaluate       every ``eval_every`` env steps, deterministic episodes on a separate env
8. checkpoint     every ``checkpoint_every`` env steps, everything needed to resume bit-for-bit

Outputs in ``output_dir``: metrics.jsonl, checkpoints/step_*.pt (periodic, resumable),
checkpoint.pt (final), learning_curve.png, summary.json.

Resume (``resume=True``) continues from the newest checkpoints/step_*.pt that matches its manifest
(step_*.json, size and sha256, written after the file; a damaged one is reported and passed over);
SIGINT/SIGTERM checkpoint after the current update and stop (exit 130/143). The checkpoint holds the
agent, the optimiser, the normaliser, the pickled training envs and every RNG (action sampling,
minibatch shuffles, torch/numpy globals), and evaluation episodes are seeded by their index, so a
resumed run writes the same metrics.jsonl and summary as an uninterrupted one -- bit for bit, except
the wall-clock fields (``time/*``, ``*_s``), which measure this machine.

Time: ``train_s`` is rollouts + updates + logging, ``eval_s`` evaluations (kept apart so that
"seconds to solve" does not depend on how often one evaluates); checkpoint writes are in neither.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from rl_core.advantages import gae, reward_to_go
from rl_core.infra.config import UserError
from rl_core.control.agents import ActorCritic, action_spec, observation_dim
from rl_core.control.config import ControlConfig
from rl_core.control.rollout import (
    Normalizer,
    RolloutCollector,
    evaluate_episodes,
    make_vec_env,
    policy_fn,
)
from rl_core.kl import kl_estimate, ppo_penalty_coef_update
from rl_core.ppo import ppo_update
from rl_core.infra.runs import (
    SUMMARY_FILE,
    MetricsLogger,
    StopRequested,
    StopSignals,
    manifest_problem,
    read_metrics,
    write_json,
    write_manifest,
)

CHECKPOINT_DIR = "checkpoints"
FINAL_CHECKPOINT = "checkpoint.pt"
CURVE_FILE = "learning_curve.png"
EVAL_SEED_OFFSET = 1_000_003  # evaluation episodes never share seeds with training envs

_LOSS_KIND = {"reinforce": "pg", "reinforce_baseline": "pg", "a2c": "pg", "ppo": "clip", "ppo_kl": "kl_penalty"}


def train_control(cfg: ControlConfig, resume: bool = False) -> dict[str, Any]:
    """Train (or, with ``cfg.eval_only``, evaluate) an agent; return the summary dict."""
    # ---- 0. setup: threads, seeds, envs, agent, optimiser, logger (and resume)
    torch.set_num_threads(cfg.torch_threads)  # after the CLI's default: tiny MLPs want 1 thread
    out = Path(cfg.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    if cfg.eval_only:
        return evaluate_checkpoint(cfg)
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed % 2**32)

    envs = make_vec_env(cfg.env_id, cfg.num_envs, cfg.vectorization)
    spec = action_spec(envs.single_action_space)
    obs_dim = observation_dim(envs.single_observation_space)
    eval_envs = make_vec_env(cfg.env_id, cfg.eval_episodes, cfg.vectorization)
    agent = build_agent(cfg, obs_dim, spec)
    params = list(agent.parameters())
    # fused Adam: one kernel for all parameters instead of a Python loop over them (~0.3 ms a step)
    optimizer = torch.optim.Adam(params, lr=cfg.lr, eps=cfg.adam_eps, fused=True)
    normalizer = Normalizer(obs_dim, cfg.num_envs, norm_obs=cfg.norm_obs, norm_reward=cfg.norm_reward,
                            gamma=cfg.gamma, clip_obs=cfg.clip_obs, clip_reward=cfg.clip_reward)
    collector = RolloutCollector(envs, spec, normalizer, seed=cfg.seed)
    sample_gen = torch.Generator().manual_seed(cfg.seed)  # action sampling
    shuffle_gen = torch.Generator().manual_seed(cfg.seed + 1)  # minibatch shuffles

    state = {"env_steps": 0, "iteration": 0, "evals": [], "kl_coef": cfg.kl_coef, "solved": None,
             "train_s": 0.0, "eval_s": 0.0, "next_eval": cfg.eval_every or math.inf,
             "next_checkpoint": cfg.checkpoint_every or math.inf}
    ckpt_path = usable_checkpoint(out) if resume else None
    if ckpt_path is not None:
        ckpt = load_checkpoint(ckpt_path)
        agent.load_state_dict(ckpt["agent"])
        optimizer.load_state_dict(ckpt["optimizer"])
        normalizer.load_state_dict(ckpt["normalizer"])
        collector.load_state_dict(ckpt["collector"])
        sample_gen.set_state(ckpt["rng"]["sample"])
        shuffle_gen.set_state(ckpt["rng"]["shuffle"])
        torch.set_rng_state(ckpt["rng"]["torch"])
        np.random.set_state(ckpt["rng"]["numpy"])
        state = ckpt["state"]
        print(f"resuming from {ckpt_path} at env step {state['env_steps']}", file=sys.stderr)
    else:
        if resume:
            print(f"--resume: no checkpoint in {out / CHECKPOINT_DIR}; starting from scratch", file=sys.stderr)
        for stale in (out / CHECKPOINT_DIR).glob("step_*.pt"):  # a fresh run must not resume another's
            stale.unlink()
    logger = MetricsLogger(out, tensorboard=cfg.tensorboard,
                           truncate_after_step=state["env_steps"] if ckpt_path is not None else None)

    from tqdm.auto import tqdm

    bar = tqdm(total=cfg.total_env_steps, initial=min(state["env_steps"], cfg.total_env_steps),
               disable=not cfg.progress, unit="step", dynamic_ncols=True, file=sys.stderr)
    t_last = time.perf_counter()
    loss_kind = _LOSS_KIND[cfg.algo]
    signals = StopSignals("control").install()  # SIGINT/SIGTERM: checkpoint after this update, then stop
    skipped = [0]

    def clip_grad_norm(params: list[torch.nn.Parameter], max_norm: float) -> float:
        # Non-finite guard: a NaN/inf loss or gradient never reaches the weights (Adam skips grad-less params)
        norm = float(torch.nn.utils.clip_grad_norm_(params, max_norm))
        if not math.isfinite(norm):
            where = f"update {state['iteration'] + 1} (env step {state['env_steps']})"
            if cfg.on_nonfinite == "stop":
                raise UserError(f"control: non-finite loss or gradient (grad norm {norm}) at {where}; "
                                "lower lr or set on_nonfinite: skip")
            print(f"warning: control: non-finite loss or gradient (grad norm {norm}) at {where}; minibatch "
                  "update skipped", file=sys.stderr, flush=True)
            skipped[0] += 1
            for p in params:
                p.grad = None
        return norm

    while state["env_steps"] < cfg.total_env_steps and not (cfg.stop_on_solve and state["solved"]):
        # ---- 1. rollout: [N, T] tensors; mask = real transitions (env_steps counts only those)
        rollout = collector.collect(agent, cfg.n_steps, sample_gen)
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
        def evaluate(mb: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
            return agent.evaluate(mb["obs"], mb["actions"])

        n_rows = int(keep.sum())
        stats: dict[str, float] = {}
        if n_rows > 0:  # (plain REINFORCE: a rollout in which no episode finished has nothing to learn)
            stats = ppo_update(
                evaluate, batch, optimizer, params,
                n_epochs=cfg.n_epochs, minibatch_size=cfg.minibatch_size or n_rows, clip_eps=clip_eps,
                vf_coef=cfg.vf_coef, ent_coef=cfg.ent_coef, max_grad_norm=cfg.max_grad_norm,
                value_clip_eps=cfg.value_clip_eps, target_kl=cfg.target_kl if cfg.algo == "ppo" else None,
                loss_kind=loss_kind, kl_coef=state["kl_coef"], normalize_advantages=cfg.normalize_advantages,
                lr=lr, generator=shuffle_gen, clip_grad_norm=clip_grad_norm,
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

        # ---- 6. log
        now = time.perf_counter()
        state["train_s"] += now - t_last
        state["env_steps"], state["iteration"] = env_steps, state["iteration"] + 1
        row = train_metrics(stats, rollout, lr, clip_eps, cfg)
        if skipped[0]:
            row["optim/skipped_minibatches"], skipped[0] = skipped[0], 0
        row["time/fps"] = rollout["env_steps"] / max(now - t_last, 1e-9)
        bar.update(min(env_steps, cfg.total_env_steps) - bar.n)

        # ---- 7. evaluate (its time is kept apart from training time)
        if env_steps >= state["next_eval"]:
            row.update(run_evaluation(agent, normalizer, eval_envs, cfg, state))
            while state["next_eval"] <= env_steps:
                state["next_eval"] += cfg.eval_every
            bar.set_postfix(eval=f"{row['eval/mean_return']:.1f}")
        row["time/train_s"], row["time/elapsed_s"] = state["train_s"], state["train_s"] + state["eval_s"]
        logger.log(row, step=env_steps)

        # ---- 8. checkpoint
        saved = env_steps >= state["next_checkpoint"]
        if saved:
            while state["next_checkpoint"] <= env_steps:
                state["next_checkpoint"] += cfg.checkpoint_every
            save_checkpoint(out, cfg, agent, optimizer, normalizer, collector, sample_gen, shuffle_gen, state)
        if signals.requested:
            path = save_checkpoint(out, cfg, agent, optimizer, normalizer, collector, sample_gen, shuffle_gen,
                                   state) if not saved else latest_checkpoint(out)
            signals.restore()
            bar.close()
            raise StopRequested(f"control: stopped by {signals.name} at env step {env_steps}; checkpoint {path} "
                                "saved; continue with --resume", signals.signum)
        t_last = time.perf_counter()
    signals.restore()

    # ---- 9. finish: a last evaluation if the last update was not evaluated, final checkpoint,
    #         learning curve, summary
    if not state["evals"] or state["evals"][-1]["env_steps"] != state["env_steps"]:
        row = run_evaluation(agent, normalizer, eval_envs, cfg, state)
        row["time/train_s"], row["time/elapsed_s"] = state["train_s"], state["train_s"] + state["eval_s"]
        logger.log(row, step=state["env_steps"])
    path = save_checkpoint(out, cfg, agent, optimizer, normalizer, collector, sample_gen, shuffle_gen, state)
    import shutil

    shutil.copyfile(path, out / FINAL_CHECKPOINT)
    bar.close()
    logger.close()
    collector.envs.close()
    eval_envs.close()
    summary = make_summary(cfg, state)
    write_json(out / SUMMARY_FILE, summary)
    if cfg.plot:
        plot_learning_curve(out, cfg)
    return summary


# ------------------------------------------------------------------------------- phase 3
def returns_and_advantages(cfg: ControlConfig, ro: dict[str, Any]
                           ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(advantages, returns, mask)``, all ``[N, T]``; ``mask`` selects the rows trained on.

    * reinforce: ``A_t = G_t`` (reward-to-go, seed notes sec. 2.4). With no critic the return of an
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


def run_evaluation(agent: ActorCritic, normalizer: Normalizer, eval_envs: Any, cfg: ControlConfig,
                   state: dict[str, Any]) -> dict[str, Any]:
    """Deterministic evaluation; records it in ``state`` (history, first solve) and returns eval/* metrics."""
    t0 = time.perf_counter()
    index = len(state["evals"])
    returns, lengths = evaluate_episodes(policy_fn(agent, normalizer), eval_envs,
                                         seed=cfg.seed + EVAL_SEED_OFFSET + index * cfg.eval_episodes)
    state["eval_s"] += time.perf_counter() - t0
    mean = float(np.mean(returns))
    record = {"env_steps": state["env_steps"], "mean_return": mean, "std_return": float(np.std(returns)),
              "train_s": state["train_s"], "elapsed_s": state["train_s"] + state["eval_s"]}
    state["evals"].append(record)
    if cfg.solve_threshold is not None and state["solved"] is None and mean >= cfg.solve_threshold:
        state["solved"] = record
    return {"eval/mean_return": mean, "eval/std_return": record["std_return"],
            "eval/mean_length": float(np.mean(lengths)), "eval/episodes": len(returns)}


def make_summary(cfg: ControlConfig, state: dict[str, Any]) -> dict[str, Any]:
    evals = state["evals"]
    best = max(evals, key=lambda e: e["mean_return"])
    solved = state["solved"]
    return {
        "env_id": cfg.env_id, "algo": cfg.algo, "seed": cfg.seed,
        "env_steps": state["env_steps"], "iterations": state["iteration"],
        "final_eval_mean_return": evals[-1]["mean_return"], "final_eval_std_return": evals[-1]["std_return"],
        "best_eval_mean_return": best["mean_return"], "best_eval_env_steps": best["env_steps"],
        "solve_threshold": cfg.solve_threshold,
        "solved": solved is not None,
        "steps_to_threshold": None if solved is None else solved["env_steps"],
        # wall-clock to the first solving evaluation: training time only, and including evaluations
        "train_s_to_threshold": None if solved is None else solved["train_s"],
        "elapsed_s_to_threshold": None if solved is None else solved["elapsed_s"],
        "train_s": state["train_s"], "eval_s": state["eval_s"], "wall_clock_s": state["train_s"] + state["eval_s"],
        "evals": evals,
    }


# --------------------------------------------------------------------------- checkpoints
def save_checkpoint(out: Path, cfg: ControlConfig, agent: ActorCritic, optimizer: torch.optim.Optimizer,
                    normalizer: Normalizer, collector: RolloutCollector, sample_gen: torch.Generator,
                    shuffle_gen: torch.Generator, state: dict[str, Any]) -> Path:
    """Write checkpoints/step_<env_steps>.pt atomically and prune to the newest ``keep_checkpoints``."""
    import copy
    import os

    ckpt = {
        "format": "rlhf.control/1",
        "config": dataclasses.asdict(cfg),
        "obs_dim": agent.actor[0].in_features,
        "action_spec": collector.spec,
        "agent": agent.state_dict(),
        "optimizer": optimizer.state_dict(),
        "normalizer": normalizer.state_dict(),
        "collector": collector.state_dict(),
        "rng": {"sample": sample_gen.get_state(), "shuffle": shuffle_gen.get_state(),
                "torch": torch.get_rng_state(), "numpy": np.random.get_state()},
        "state": copy.deepcopy(state),
    }
    for name, p in agent.state_dict().items():
        if p.is_floating_point() and not torch.isfinite(p).all():
            raise UserError(f"control: parameter {name} is non-finite at env step {state['env_steps']}; "
                            "checkpoint not written")
    folder = out / CHECKPOINT_DIR
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"step_{state['env_steps']:09d}.pt"
    tmp = path.with_suffix(".pt.tmp")
    try:
        torch.save(ckpt, tmp)
        _manifest(path).unlink(missing_ok=True)
        os.replace(tmp, path)
        write_manifest(_manifest(path), [path])  # last: size and sha256, checked on resume
    except (OSError, UserError) as e:  # a full disk: the earlier checkpoints are untouched
        tmp.unlink(missing_ok=True)
        raise UserError(f"control: could not write checkpoint {path} ({getattr(e, 'strerror', None) or e}); "
                        "the earlier checkpoints are intact") from None
    older = [p for p in sorted(folder.glob("step_*.pt")) if p.name < path.name]
    for old in older[:max(0, len(older) - (cfg.keep_checkpoints - 1))]:
        old.unlink(missing_ok=True)
        _manifest(old).unlink(missing_ok=True)
    return path


def _manifest(path: Path) -> Path:
    """The manifest of checkpoint ``step_N.pt``: ``step_N.json`` (size and sha256, written after the file)."""
    return path.with_suffix(".json")


def usable_checkpoint(out: Path) -> Path | None:
    """The newest periodic checkpoint that matches its manifest (None when there is none); newer damaged or
    incomplete ones are reported (one line each on stderr) and passed over."""
    usable, bad = None, []
    for path in sorted((out / CHECKPOINT_DIR).glob("step_*.pt"), reverse=True):
        problem = manifest_problem(_manifest(path))
        if problem is None:
            usable = path
            break
        bad.append((path, problem))
    then = f"resuming from {usable.name}" if usable else "starting from scratch"
    for b, why in bad:
        print(f"warning: checkpoint {b} is damaged or incomplete ({why}); {then}", file=sys.stderr, flush=True)
    return usable


def latest_checkpoint(out: Path) -> Path | None:
    found = sorted((out / CHECKPOINT_DIR).glob("step_*.pt"))
    return found[-1] if found else None


def load_checkpoint(path: Path) -> dict[str, Any]:
    try:
        # our own file: it holds numpy arrays and the pickled envs, so not weights_only
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except (OSError, RuntimeError, EOFError, ValueError) as e:
        raise UserError(f"cannot read checkpoint {path}: {e}") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != "rlhf.control/1":
        raise UserError(f"{path} is not an `rlhf control` checkpoint")
    return ckpt


def evaluate_checkpoint(cfg: ControlConfig) -> dict[str, Any]:
    """eval_only: load ``cfg.checkpoint`` (a file, or a run directory's checkpoint.pt / newest
    periodic checkpoint), run ``eval_episodes`` deterministic episodes, write summary.json."""
    src = Path(cfg.checkpoint or "")
    if src.is_dir():
        src = src / FINAL_CHECKPOINT if (src / FINAL_CHECKPOINT).is_file() else (latest_checkpoint(src) or src)
    if not src.is_file():
        raise UserError(f"checkpoint not found: {cfg.checkpoint}")
    ckpt = load_checkpoint(src)
    saved = ControlConfig(**{**ckpt["config"], "eval_only": False, "checkpoint": None})
    if saved.env_id != cfg.env_id:
        raise UserError(f"checkpoint {src} was trained on {saved.env_id}, not env_id={cfg.env_id}")
    torch.manual_seed(cfg.seed)
    agent = build_agent(saved, ckpt["obs_dim"], ckpt["action_spec"])
    agent.load_state_dict(ckpt["agent"])
    normalizer = Normalizer(ckpt["obs_dim"], saved.num_envs, norm_obs=saved.norm_obs,
                            norm_reward=saved.norm_reward, gamma=saved.gamma, clip_obs=saved.clip_obs,
                            clip_reward=saved.clip_reward)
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


# ------------------------------------------------------------------------------ the plot
def plot_learning_curve(out: Path, cfg: ControlConfig) -> Path | None:
    """learning_curve.png: deterministic eval mean +- std and training episode returns vs env steps."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # plotting is a convenience, not a reason to fail a finished run
        print("matplotlib not installed: no learning curve", file=sys.stderr)
        return None
    rows = read_metrics(out)
    train = [(r["step"], r["train/episode_return"]) for r in rows if "train/episode_return" in r]
    evals = [(r["step"], r["eval/mean_return"], r["eval/std_return"]) for r in rows if "eval/mean_return" in r]
    fig, ax = plt.subplots(figsize=(7, 4), dpi=100)
    if train:
        ax.plot(*zip(*train), color="tab:blue", alpha=0.35, lw=1, label="train episodes (mean per rollout)")
    if evals:
        steps, mean, std = map(np.asarray, zip(*evals))
        ax.plot(steps, mean, "o-", color="tab:orange", ms=3, label=f"eval ({cfg.eval_episodes} deterministic episodes)")
        ax.fill_between(steps, mean - std, mean + std, color="tab:orange", alpha=0.2)
    if cfg.solve_threshold is not None:
        ax.axhline(cfg.solve_threshold, color="gray", ls="--", lw=1, label=f"threshold {cfg.solve_threshold:g}")
    ax.set_xlabel("env steps")
    ax.set_ylabel("episode return")
    ax.set_title(f"{cfg.algo} on {cfg.env_id} (seed {cfg.seed})")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    path = out / CURVE_FILE
    fig.savefig(path)
    plt.close(fig)
    return path
