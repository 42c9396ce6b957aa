"""`rlhf offline`: record data sets from the project's own agents, then learn from them without
touching the environment -- behaviour cloning, IQL and CQL -- and evaluate the result online.

``mode: collect`` runs each behaviour policy in ``sources`` (``random``, or an `rlhf control`
checkpoint, sampled or greedy) for its ``source_episodes`` and writes ONE Minari data set (arrow
format, under ``datasets_dir``) holding all of them: a mixture is simply several sources. Episodes
are written with :func:`minari.create_dataset_from_buffers`; Minari's ``DataCollector`` wrapper would
do the same but needs jax, which the project does not install.

``mode: train`` (Kostrikov et al. 2022 for IQL, Kumar et al. 2020 for CQL; the losses are
:mod:`rl_core.offline`, the TD targets and Polyak averaging :mod:`rl_core.offpolicy`), per step:

1. sample      ``batch_size`` transitions ``(s, a, r, s', terminated)`` uniformly from the data set
               (an episode cut by its time limit is not terminal: its last s' is real and bootstraps)
2. bc          ``-log pi(a|s)``
   iql         V <- expectile of min(Q1', Q2')(s, a); Q1, Q2 <- r + gamma V(s'); pi <- AWR with
               ``exp(inverse_temperature * (min Q'(s, a) - V(s)))``; target Qs Polyak-averaged
   cql         Q <- r + gamma max_a' Q'(s', a') plus ``cql_alpha * (logsumexp_a Q(s, a) - Q(s, a_data))``;
               the policy is greedy in Q
3. log         metrics.jsonl every ``log_every`` steps
4. evaluate    every ``eval_every`` steps, deterministic episodes in the real environment

Outputs: summary.json (the data set's own mean return, the evaluations), checkpoint.pt (networks,
observation statistics, config), learning_curve.png.
"""

from __future__ import annotations

import copy
import dataclasses
import os
import sys
import time
import warnings
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
import torch
from torch import nn

from rl_core.control.agents import ActorCritic, action_spec, mlp, observation_dim
from rl_core.control.config import ControlConfig
from rl_core.control.offline_config import OfflineConfig
from rl_core.control.rollout import Normalizer, evaluate_episodes, make_vec_env
from rl_core.control.run import plot_eval_curve
from rl_core.control.train import build_agent
from rl_core.infra.config import UserError
from rl_core.infra.runs import SUMMARY_FILE, MetricsLogger, read_metrics, write_json
from rl_core.offline import awr_loss, bc_loss, cql_penalty, expectile_loss
from rl_core.offpolicy import polyak_update, q_learning_target, q_regression_loss, td_target

CHECKPOINT_FILE = "checkpoint.pt"
CURVE_FILE = "learning_curve.png"
CHECKPOINT_FORMAT = "rlhf.offline/1"
EVAL_SEED_OFFSET = 1_000_003  # evaluation episodes never share seeds with collected ones


def run_offline(cfg: OfflineConfig, resume: bool = False) -> dict[str, Any]:
    """``collect`` or ``train`` (see the module docstring); returns the summary dict.

    Runs are short (a minute or two on a CPU): ``resume`` starts them again from scratch.
    """
    del resume
    torch.set_num_threads(cfg.torch_threads)
    Path(cfg.output_dir).mkdir(parents=True, exist_ok=True)
    return collect(cfg) if cfg.mode == "collect" else train_offline(cfg)


# ------------------------------------------------------------------------------ data sets
@contextmanager
def datasets_root(path: str) -> Iterator[None]:
    """Point Minari at ``path`` (its ``MINARI_DATASETS_PATH``) for the duration of the block."""
    previous = os.environ.get("MINARI_DATASETS_PATH")
    Path(path).mkdir(parents=True, exist_ok=True)
    os.environ["MINARI_DATASETS_PATH"] = str(Path(path).resolve())
    try:
        yield
    finally:
        if previous is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = previous


def load_control_policy(path: str, env_id: str, sample: bool, seed: int) -> Callable[[np.ndarray], Any]:
    """The policy of an `rlhf control` checkpoint (file, or run directory's checkpoint.pt) as a function
    of one raw observation: sampled from pi(.|s), or its argmax / mean when ``sample`` is false."""
    src = Path(path)
    if src.is_dir():
        src = src / "checkpoint.pt"
    if not src.is_file():
        raise UserError(f"sources: no such checkpoint {path}")
    try:
        ckpt = torch.load(src, map_location="cpu", weights_only=False)  # our own file (numpy arrays inside)
    except (OSError, RuntimeError, EOFError, ValueError) as e:
        raise UserError(f"cannot read checkpoint {src}: {e}") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != "rlhf.control/1" or "action_spec" not in ckpt:
        raise UserError(f"{src} is not an `rlhf control` on-policy checkpoint")
    known = {f.name for f in dataclasses.fields(ControlConfig)}
    saved = ControlConfig(**{k: v for k, v in ckpt["config"].items() if k in known})
    if saved.env_id != env_id:
        raise UserError(f"checkpoint {src} was trained on {saved.env_id}, not env_id={env_id}")
    agent = build_agent(saved, ckpt["obs_dim"], ckpt["action_spec"])
    agent.load_state_dict(ckpt["agent"])
    normalizer = Normalizer(ckpt["obs_dim"], 1, norm_obs=saved.norm_obs, norm_reward=False, gamma=saved.gamma,
                            clip_obs=saved.clip_obs)
    normalizer.load_state_dict(ckpt["normalizer"])
    generator = torch.Generator().manual_seed(seed)

    def act(obs: np.ndarray) -> Any:
        with torch.inference_mode():
            x = torch.as_tensor(normalizer.obs(np.asarray(obs)[None]))
            a, _, _ = agent.act(x, generator, deterministic=not sample)
        return a[0].numpy() if agent.kind == "box" else int(a[0])

    return act


def collect(cfg: OfflineConfig) -> dict[str, Any]:
    """Record ``source_episodes[i]`` episodes of each ``sources[i]`` into the Minari data set ``cfg.dataset``."""
    import gymnasium as gym
    import minari
    from minari.data_collector.episode_buffer import EpisodeBuffer

    env = make_vec_env(cfg.env_id, 1).envs[0]  # one-line errors for unknown ids
    buffers, per_source, episode = [], [], 0
    for i, (source, n) in enumerate(zip(cfg.sources, cfg.source_episodes)):
        if source == "random":
            env.action_space.seed(cfg.seed + i)
            policy: Callable[[np.ndarray], Any] = lambda obs: env.action_space.sample()  # noqa: E731
        else:
            policy = load_control_policy(source, cfg.env_id, cfg.sample_actions, cfg.seed + i)
        returns = []
        for _ in range(n):
            obs, _ = env.reset(seed=cfg.seed * 100_003 + episode)
            observations, actions, rewards, terminations, truncations = [obs], [], [], [], []
            done = False
            while not done:
                a = policy(obs)
                if isinstance(env.action_space, gym.spaces.Box):
                    a = np.clip(a, env.action_space.low, env.action_space.high)
                obs, r, terminated, truncated, _ = env.step(a)
                observations.append(obs)
                actions.append(a)
                rewards.append(float(r))
                terminations.append(bool(terminated))
                truncations.append(bool(truncated))
                done = terminated or truncated
            buffers.append(EpisodeBuffer(id=episode, observations=np.asarray(observations),
                                         actions=np.asarray(actions), rewards=np.asarray(rewards),
                                         terminations=np.asarray(terminations),
                                         truncations=np.asarray(truncations), infos={}))
            returns.append(float(np.sum(rewards)))
            episode += 1
        per_source.append({"source": source, "episodes": n, "mean_return": float(np.mean(returns)),
                           "std_return": float(np.std(returns)), "steps": int(sum(len(b.rewards) for b in
                                                                                  buffers[-n:]))})
        print(f"collect: {source}: {n} episodes, mean return {per_source[-1]['mean_return']:.1f}",
              file=sys.stderr, flush=True)
    with datasets_root(cfg.datasets_dir):
        if cfg.dataset in minari.list_local_datasets():
            minari.delete_dataset(cfg.dataset)  # the CLI's output_dir guard already refused a rerun by mistake
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)  # Minari asks for an author, an e-mail, an eval env
                minari.create_dataset_from_buffers(
                    cfg.dataset, buffers, env=env, algorithm_name="+".join(Path(s).name for s in cfg.sources),
                    description=f"{cfg.env_id} episodes from: " + ", ".join(f"{s['source']} x {s['episodes']}"
                                                                             for s in per_source),
                    data_format="arrow")
        except ValueError as e:
            raise UserError(f"dataset {cfg.dataset!r}: {e}") from None
    env.close()
    all_returns = [float(np.sum(b.rewards)) for b in buffers]
    summary = {"mode": "collect", "env_id": cfg.env_id, "dataset": cfg.dataset, "datasets_dir": cfg.datasets_dir,
               "episodes": len(buffers), "steps": int(sum(len(b.rewards) for b in buffers)),
               "mean_return": float(np.mean(all_returns)), "sources": per_source}
    Path(cfg.output_dir).mkdir(parents=True, exist_ok=True)
    write_json(Path(cfg.output_dir) / SUMMARY_FILE, summary)
    return summary


def load_transitions(datasets_dir: str, dataset: str) -> dict[str, Any]:
    """All transitions of a local Minari data set as float32 / int64 tensors ``obs``, ``actions``,
    ``rewards``, ``next_obs``, ``terminated`` (``[N, ...]``), plus its episodes' returns and spaces."""
    import minari

    with datasets_root(datasets_dir):
        if dataset not in minari.list_local_datasets():
            raise UserError(f"no data set {dataset!r} in {datasets_dir} (record one with `rlhf offline --mode "
                            f"collect --dataset {dataset}`)")
        data = minari.load_dataset(dataset)
        episodes = list(data.iterate_episodes())
    obs = np.concatenate([e.observations[:-1] for e in episodes])
    next_obs = np.concatenate([e.observations[1:] for e in episodes])
    actions = np.concatenate([e.actions for e in episodes])
    return {
        "obs": torch.as_tensor(obs, dtype=torch.float32),
        "next_obs": torch.as_tensor(next_obs, dtype=torch.float32),
        "actions": torch.as_tensor(actions, dtype=torch.int64 if actions.dtype.kind in "iu" else torch.float32),
        "rewards": torch.as_tensor(np.concatenate([e.rewards for e in episodes]), dtype=torch.float32),
        "terminated": torch.as_tensor(np.concatenate([e.terminations for e in episodes]), dtype=torch.bool),
        "episode_returns": [float(np.sum(e.rewards)) for e in episodes],
        "observation_space": data.observation_space, "action_space": data.action_space,
    }


# ---------------------------------------------------------------------------------- agents
class Standardize(nn.Module):
    """``(obs - mean) / std`` with the data set's statistics, saved with the networks."""

    def __init__(self, mean: torch.Tensor, std: torch.Tensor):
        super().__init__()
        self.register_buffer("mean", mean.clone())
        self.register_buffer("std", std.clone())

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return (obs - self.mean) / self.std


def build_networks(cfg: OfflineConfig, obs_dim: int, spec: dict[str, Any]) -> dict[str, nn.Module]:
    """bc: ``policy``; iql: ``policy``, ``value``, ``q`` (two Q heads, ``[2, B, A]`` via a stacked MLP pair)
    and ``q_target``; cql: ``q`` (one head) and ``q_target``. Q networks map s to all actions' values."""
    hidden = list(cfg.hidden_sizes)
    nets: dict[str, nn.Module] = {}
    if cfg.algo in ("bc", "iql"):
        nets["policy"] = ActorCritic(obs_dim, spec, hidden, activation="relu", critic=False)
    if cfg.algo in ("iql", "cql"):
        if spec["kind"] != "discrete":
            raise UserError(f"algo {cfg.algo} needs a Discrete action space here; {cfg.env_id} has Box actions "
                            "(use algo: bc)")
        heads = 2 if cfg.algo == "iql" else 1  # IQL's clipped double Q; CQL's penalty keeps one honest
        nets["q"] = nn.ModuleList(mlp([obs_dim, *hidden, spec["n"]], "relu", False, 1.0) for _ in range(heads))
        nets["q_target"] = copy.deepcopy(nets["q"]).requires_grad_(False)
    if cfg.algo == "iql":
        nets["value"] = mlp([obs_dim, *hidden, 1], "relu", False, 1.0)
    return nets


def q_all(q: nn.Module, obs: torch.Tensor) -> torch.Tensor:
    """``[K, B, A]``: every head's values of every action."""
    return torch.stack([head(obs) for head in q])


def greedy_action_fn(cfg: OfflineConfig, nets: dict[str, nn.Module], std: Standardize
                     ) -> Callable[[np.ndarray], np.ndarray]:
    """The deterministic policy evaluated online: the policy's argmax / mean (bc, iql), argmax_a Q (cql)."""

    def act(obs: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            x = std(torch.as_tensor(np.asarray(obs), dtype=torch.float32))
            if cfg.algo == "cql":
                return q_all(nets["q"], x)[0].argmax(dim=-1).numpy()
            return nets["policy"].act(x, deterministic=True)[0].numpy()

    return act


# ---------------------------------------------------------------------------------- training
def update(cfg: OfflineConfig, nets: dict[str, nn.Module], optimizers: dict[str, torch.optim.Optimizer],
           batch: dict[str, torch.Tensor]) -> dict[str, float]:
    """One gradient step of ``cfg.algo`` on ``batch`` (observations already standardised)."""
    s, a, r, s2, term = batch["obs"], batch["actions"], batch["rewards"], batch["next_obs"], batch["terminated"]
    stats: dict[str, float] = {}
    if cfg.algo == "bc":
        logprobs, _, _ = nets["policy"].evaluate(s, a)
        loss, st = bc_loss(logprobs)
        _step(optimizers["policy"], loss)
        return {"loss/policy": st["policy_loss"]}
    if cfg.algo == "iql":
        # value: an upper expectile of the target Qs at the data's actions (eq. 5)
        with torch.no_grad():
            q_data_target = q_all(nets["q_target"], s).gather(-1, a.view(1, -1, 1).expand(2, -1, 1)).squeeze(-1)
            q_data_target = q_data_target.min(dim=0).values
        values = nets["value"](s).squeeze(-1)
        loss_v, st_v = expectile_loss(q_data_target, values, cfg.expectile)
        _step(optimizers["value"], loss_v)
        # Q: r + gamma V(s') (eq. 6) -- no max over actions, so no action outside the data is ever valued
        with torch.no_grad():
            targets = td_target(r, nets["value"](s2).squeeze(-1), term, cfg.gamma)
        q_data = q_all(nets["q"], s).gather(-1, a.view(1, -1, 1).expand(2, -1, 1)).squeeze(-1)
        loss_q, st_q = q_regression_loss(q_data, targets, "mse")
        _step(optimizers["q"], loss_q)
        polyak_update(nets["q_target"].parameters(), nets["q"].parameters(), cfg.tau)
        # policy: advantage-weighted regression onto the data's actions (eq. 7)
        logprobs, _, _ = nets["policy"].evaluate(s, a)
        loss_pi, st_pi = awr_loss(logprobs, q_data_target - values.detach(), cfg.inverse_temperature,
                                  cfg.max_weight)
        _step(optimizers["policy"], loss_pi)
        stats.update({"loss/value": st_v["value_loss"], "loss/q": st_q["value_loss"], "q/mean": st_q["q"],
                      "value/mean": st_v["values"], "loss/policy": st_pi["policy_loss"],
                      "policy/weight_mean": st_pi["weight_mean"], "policy/weight_clipfrac": st_pi["weight_clipfrac"]})
        return stats
    # cql: DQN's target plus the conservative penalty (eq. 4)
    with torch.no_grad():
        targets = q_learning_target(r, q_all(nets["q_target"], s2)[0], term, cfg.gamma)
    q_values = q_all(nets["q"], s)[0]
    q_data = q_values.gather(-1, a.unsqueeze(-1)).squeeze(-1)
    loss_td, st_td = q_regression_loss(q_data, targets, "mse")
    penalty, st_c = cql_penalty(q_values, a)
    _step(optimizers["q"], loss_td + cfg.cql_alpha * penalty)
    polyak_update(nets["q_target"].parameters(), nets["q"].parameters(), cfg.tau)
    return {"loss/q": st_td["value_loss"], "q/mean": st_td["q"], "loss/cql_penalty": st_c["cql_penalty"],
            "q/logsumexp": st_c["q_logsumexp"]}


def _step(optimizer: torch.optim.Optimizer, loss: torch.Tensor) -> None:
    if not torch.isfinite(loss):
        raise UserError(f"offline: non-finite loss {float(loss)}; lower lr")
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()


def train_offline(cfg: OfflineConfig) -> dict[str, Any]:
    """Fit ``cfg.algo`` to the data set for ``cfg.steps`` gradient steps, evaluating online."""
    # ---- 0. setup: data, networks, optimisers, evaluation envs, logger
    torch.manual_seed(cfg.seed)
    out = Path(cfg.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    data = load_transitions(cfg.datasets_dir, cfg.dataset)
    eval_envs = make_vec_env(cfg.env_id, cfg.eval_episodes)
    spec = action_spec(eval_envs.single_action_space)
    obs_dim = observation_dim(eval_envs.single_observation_space)
    data_spec = action_spec(data["action_space"])
    if data["obs"].shape[1:] != (obs_dim,) or (data_spec["kind"], data_spec.get("n"), data_spec.get("dim")) != (
            spec["kind"], spec.get("n"), spec.get("dim")):
        raise UserError(f"data set {cfg.dataset} ({data['observation_space']}, {data['action_space']}) does not "
                        f"match {cfg.env_id} ({eval_envs.single_observation_space}, {eval_envs.single_action_space})")
    mean, std = data["obs"].mean(dim=0), data["obs"].std(dim=0).clamp(min=1e-3)
    standardize = Standardize(mean, std) if cfg.normalize_obs else Standardize(torch.zeros(obs_dim), torch.ones(obs_dim))
    nets = build_networks(cfg, obs_dim, spec)
    optimizers = {name: torch.optim.Adam(net.parameters(), lr=cfg.lr) for name, net in nets.items()
                  if name != "q_target"}
    N = data["obs"].shape[0]
    obs_n, next_obs_n = standardize(data["obs"]), standardize(data["next_obs"])
    sample_gen = torch.Generator().manual_seed(cfg.seed)
    logger = MetricsLogger(out, tensorboard=False)
    dataset_return = float(np.mean(data["episode_returns"]))
    print(f"offline {cfg.algo}: {N} transitions, {len(data['episode_returns'])} episodes, data set mean return "
          f"{dataset_return:.1f}", file=sys.stderr, flush=True)

    evals: list[dict[str, Any]] = []

    def evaluate(step: int) -> None:
        returns, _ = evaluate_episodes(greedy_action_fn(cfg, nets, standardize), eval_envs,
                                       seed=cfg.seed + EVAL_SEED_OFFSET + len(evals) * cfg.eval_episodes)
        evals.append({"step": step, "mean_return": float(np.mean(returns)), "std_return": float(np.std(returns))})
        logger.log({"eval/mean_return": evals[-1]["mean_return"], "eval/std_return": evals[-1]["std_return"]},
                   step=step)

    t0 = time.perf_counter()
    for step in range(1, cfg.steps + 1):
        # ---- 1. sample a minibatch of transitions
        idx = torch.randint(N, (cfg.batch_size,), generator=sample_gen)
        batch = {"obs": obs_n[idx], "actions": data["actions"][idx], "rewards": data["rewards"][idx],
                 "next_obs": next_obs_n[idx], "terminated": data["terminated"][idx]}
        # ---- 2. the algorithm's update
        stats = update(cfg, nets, optimizers, batch)
        # ---- 3. log
        if step % cfg.log_every == 0 or step == cfg.steps:
            logger.log({**stats, "time/train_s": time.perf_counter() - t0}, step=step)
        # ---- 4. evaluate online
        if (cfg.eval_every and step % cfg.eval_every == 0) or step == cfg.steps:
            if not evals or evals[-1]["step"] != step:
                evaluate(step)
    train_s = time.perf_counter() - t0
    logger.close()
    eval_envs.close()

    # ---- 5. checkpoint, curve, summary
    torch.save({"format": CHECKPOINT_FORMAT, "config": dataclasses.asdict(cfg), "obs_dim": obs_dim,
                "action_spec": spec, "standardize": standardize.state_dict(),
                "nets": {k: v.state_dict() for k, v in nets.items()}}, out / CHECKPOINT_FILE)
    best = max(evals, key=lambda e: e["mean_return"])
    summary = {"mode": "train", "env_id": cfg.env_id, "algo": cfg.algo, "seed": cfg.seed, "dataset": cfg.dataset,
               "transitions": N, "dataset_episodes": len(data["episode_returns"]),
               "dataset_mean_return": dataset_return, "steps": cfg.steps,
               "final_eval_mean_return": evals[-1]["mean_return"], "final_eval_std_return": evals[-1]["std_return"],
               "best_eval_mean_return": best["mean_return"], "best_eval_step": best["step"],
               "train_s": train_s, "evals": evals}
    write_json(out / SUMMARY_FILE, summary)
    if cfg.plot:
        plot_learning_curve(out, cfg, dataset_return)
    print(f"offline {cfg.algo}: final eval mean return {summary['final_eval_mean_return']:.1f} "
          f"(data set {dataset_return:.1f}), {train_s:.0f}s", file=sys.stderr, flush=True)
    return summary


def load_offline_agent(path: str | Path) -> tuple[OfflineConfig, dict[str, nn.Module], Standardize]:
    """Rebuild a trained offline agent from its checkpoint.pt (file or run directory)."""
    src = Path(path)
    if src.is_dir():
        src = src / CHECKPOINT_FILE
    try:
        ckpt = torch.load(src, map_location="cpu", weights_only=False)
    except (OSError, RuntimeError, EOFError, ValueError) as e:
        raise UserError(f"cannot read checkpoint {src}: {e}") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise UserError(f"{src} is not an `rlhf offline` checkpoint")
    cfg = OfflineConfig(**ckpt["config"])
    nets = build_networks(cfg, ckpt["obs_dim"], ckpt["action_spec"])
    for name, state in ckpt["nets"].items():
        nets[name].load_state_dict(state)
    std = Standardize(torch.zeros(ckpt["obs_dim"]), torch.ones(ckpt["obs_dim"]))
    std.load_state_dict(ckpt["standardize"])
    return cfg, nets, std


def plot_learning_curve(out: Path, cfg: OfflineConfig, dataset_return: float) -> Path | None:
    """learning_curve.png: online eval return vs gradient steps, with the data set's mean return."""
    return plot_eval_curve(
        out / CURVE_FILE, [r for r in read_metrics(out) if "eval/mean_return" in r],
        eval_label=f"{cfg.algo} ({cfg.eval_episodes} episodes)", xlabel="gradient steps",
        ylabel="online episode return", title=f"{cfg.algo} on {cfg.dataset} (seed {cfg.seed})",
        hline=dataset_return, hline_label="data set mean return")
