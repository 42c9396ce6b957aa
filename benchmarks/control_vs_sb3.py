"""`rlhf control` vs Stable-Baselines3 (and sb3-contrib for TRPO), algorithm by algorithm: env steps and
wall-clock seconds to the first deterministic evaluation at or above the threshold.

    .venv/bin/python benchmarks/control_vs_sb3.py                       # every algorithm, seeds 1 2 3
    .venv/bin/python benchmarks/control_vs_sb3.py --algos dqn sac --seeds 1 2 3 4 5

Protocol (identical for both sides):

* Ours runs ``train_control`` on ``configs/control/<env>_<algo>.yaml`` (our tuned configs); SB3 runs its
  algorithm on the rl-baselines3-zoo hyperparameters for that environment (listed in ``SB3`` below, total
  timesteps included: schedules such as DQN's exploration fraction are relative to them).
* Tasks: CartPole-v1 (ppo, trpo, dqn; threshold 475, at most 1e5 env steps) and Pendulum-v1 (sac, td3, ddpg;
  threshold -200, at most 2e4 env steps).
* Evaluation: 10 deterministic episodes on a separate eval env every ``EVAL_EVERY[env]`` env steps, at the first
  update boundary at or after each multiple (SB3's callback evaluates in ``on_rollout_start``, i.e. after its
  ``train()``; ours after the update of that iteration), plus once at the end. The eval env and its
  per-evaluation seeds are the SAME for both sides: ``make_vec_env(env_id, 10, <our config's vectorization>)``
  reset with ``seed + 1_000_003 + 10 * k`` for the k-th evaluation.
* Env steps: SB3 counts every call of its VecEnv's step times n_envs (``num_timesteps``); its VecEnv resets
  within the step that ends an episode, so each is a transition. Ours counts real transitions (``env_steps``,
  which drives our evaluation cadence and schedules): on a NEXT_STEP vector env (CartPole's native
  ``vector_entry_point``) the step after an episode's end only resets that sub-env, is masked out and not
  counted; on ``sync`` (SAME_STEP) every step is a transition. Column ``env calls`` counts ours SB3's way
  (vector-env step calls x num_envs); for SB3 it equals ``env steps``.
* Time: seconds of training only -- evaluation time is EXCLUDED on both sides, as is setup (imports, env and
  model construction).
* Both sides: ``torch.set_num_threads(1)``, CPU; each stops at its first evaluation >= threshold (or at its
  step budget). Seeds are interleaved per algorithm (ours seed 1, SB3 seed 1, ours seed 2, ...) so that both
  sides share the machine's noise.

Prints one line per run, then per algorithm the medians and the ratios ours / SB3, and writes every run to
``--out`` (JSON).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

EVAL_EPISODES = 10
TASKS = {"CartPole-v1": {"threshold": 475.0, "max_steps": 100_000, "eval_every": 5000},
         "Pendulum-v1": {"threshold": -200.0, "max_steps": 20_000, "eval_every": 1000}}
ALGOS = {"ppo": "CartPole-v1", "trpo": "CartPole-v1", "dqn": "CartPole-v1",
         "sac": "Pendulum-v1", "td3": "Pendulum-v1", "ddpg": "Pendulum-v1"}


def _linear(start: float):
    return lambda progress_remaining: progress_remaining * start


def sb3_model(algo: str, env_id: str, seed: int):
    """SB3 on the rl-zoo hyperparameters (rl-baselines3-zoo hyperparams/<algo>.yml); returns (model, total)."""
    import numpy as np
    import stable_baselines3 as sb3
    from stable_baselines3.common.env_util import make_vec_env as sb3_make_vec_env
    from stable_baselines3.common.noise import NormalActionNoise

    if algo == "ppo":
        env = sb3_make_vec_env(env_id, n_envs=8, seed=seed)
        return sb3.PPO("MlpPolicy", env, n_steps=32, batch_size=256, n_epochs=20, gamma=0.98, gae_lambda=0.8,
                       learning_rate=_linear(1e-3), clip_range=_linear(0.2), ent_coef=0.0, seed=seed, device="cpu",
                       verbose=0), 100_000
    if algo == "trpo":
        from sb3_contrib import TRPO

        env = sb3_make_vec_env(env_id, n_envs=2, seed=seed)
        return TRPO("MlpPolicy", env, n_steps=512, batch_size=512, cg_damping=1e-3, gae_lambda=0.98, gamma=0.99,
                    learning_rate=1e-3, n_critic_updates=20, seed=seed, device="cpu", verbose=0), 100_000
    env = sb3_make_vec_env(env_id, n_envs=1, seed=seed)
    if algo == "dqn":
        return sb3.DQN("MlpPolicy", env, learning_rate=2.3e-3, batch_size=64, buffer_size=100_000,
                       learning_starts=1000, gamma=0.99, target_update_interval=10, train_freq=256,
                       gradient_steps=128, exploration_fraction=0.16, exploration_final_eps=0.04,
                       policy_kwargs=dict(net_arch=[256, 256]), seed=seed, device="cpu", verbose=0), 50_000
    if algo == "sac":
        return sb3.SAC("MlpPolicy", env, learning_rate=1e-3, seed=seed, device="cpu", verbose=0), 20_000
    noise = NormalActionNoise(mean=np.zeros(1), sigma=0.1 * np.ones(1))
    cls = {"td3": sb3.TD3, "ddpg": sb3.DDPG}[algo]
    return cls("MlpPolicy", env, gamma=0.98, buffer_size=200_000, learning_starts=10_000, action_noise=noise,
               gradient_steps=1, train_freq=1, learning_rate=1e-3, policy_kwargs=dict(net_arch=[400, 300]),
               seed=seed, device="cpu", verbose=0), 20_000


def run_ours(algo: str, config: Path, seed: int) -> dict:
    from cli.config import build_config, load_yaml
    from rl_core.control.config import ControlConfig
    from rl_core.control.train import train_control

    task = TASKS[ALGOS[algo]]
    with tempfile.TemporaryDirectory() as tmp:
        data = {**load_yaml(config), "seed": seed, "output_dir": tmp, "eval_every": task["eval_every"],
                "eval_episodes": EVAL_EPISODES, "solve_threshold": task["threshold"], "stop_on_solve": True,
                "total_env_steps": task["max_steps"], "torch_threads": 1, "tensorboard": False, "progress": False,
                "plot": False, "checkpoint_every": 0}
        cfg = build_config(ControlConfig, data)
        summary = train_control(cfg)
    # env_calls: SB3's way of counting (vector-env step calls x num_envs); with a NEXT_STEP env it exceeds steps
    # (real transitions) by the reset-only steps. With stop_on_solve the run ends at the solving evaluation.
    calls = summary["vector_steps"] * cfg.num_envs
    return {"solved": summary["solved"], "steps": summary["steps_to_threshold"],
            "env_calls": calls if summary["solved"] else None,
            "seconds": summary["train_s_to_threshold"], "final_steps": summary["env_steps"],
            "train_s": summary["train_s"], "evals": [round(e["mean_return"], 1) for e in summary["evals"]]}


def run_sb3(algo: str, seed: int, vectorization: str) -> dict:
    import numpy as np
    import torch
    from stable_baselines3.common.callbacks import BaseCallback

    from rl_core.control.rollout import evaluate_episodes, make_vec_env
    from rl_core.control.run import EVAL_SEED_OFFSET

    env_id = ALGOS[algo]
    task = TASKS[env_id]

    class EvalEvery(BaseCallback):
        """Evaluate after each train() once num_timesteps crosses a multiple of eval_every; stop at the threshold."""

        def __init__(self) -> None:
            super().__init__()
            self.eval_envs = make_vec_env(env_id, EVAL_EPISODES, vectorization)
            self.next_eval, self.evals, self.eval_s, self.solved = task["eval_every"], [], 0.0, None

        def _policy(self, obs: np.ndarray) -> np.ndarray:
            return self.model.predict(obs, deterministic=True)[0]

        def _evaluate(self) -> None:
            t0 = time.perf_counter()
            returns, _ = evaluate_episodes(self._policy, self.eval_envs,
                                           seed=seed + EVAL_SEED_OFFSET + len(self.evals) * EVAL_EPISODES)
            self.eval_s += time.perf_counter() - t0
            mean = float(np.mean(returns))
            self.evals.append((self.num_timesteps, mean))
            if self.solved is None and mean >= task["threshold"]:
                self.solved = (self.num_timesteps, time.perf_counter() - self.t_start - self.eval_s)

        def _on_training_start(self) -> None:
            self.t_start = time.perf_counter()

        def _on_rollout_start(self) -> None:  # after the previous train(): the policy saw every step
            if self.num_timesteps >= self.next_eval:
                self._evaluate()
                while self.next_eval <= self.num_timesteps:
                    self.next_eval += task["eval_every"]

        def _on_step(self) -> bool:
            return self.solved is None

        def _on_training_end(self) -> None:
            if self.solved is None and (not self.evals or self.evals[-1][0] != self.num_timesteps):
                self._evaluate()

    model, total = sb3_model(algo, env_id, seed)
    callback = EvalEvery()
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    model.learn(total_timesteps=total, callback=callback)
    train_s = time.perf_counter() - t0 - callback.eval_s
    model.get_env().close()
    solved = callback.solved
    return {"solved": solved is not None, "steps": None if solved is None else solved[0],
            "env_calls": None if solved is None else solved[0],  # every SB3 VecEnv step is a transition
            "seconds": None if solved is None else solved[1], "final_steps": model.num_timesteps,
            "train_s": train_s, "evals": [round(m, 1) for _, m in callback.evals]}


def _median(xs: list) -> float | None:
    xs = [x for x in xs if x is not None]
    return statistics.median(xs) if xs else None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--algos", nargs="+", choices=list(ALGOS), default=list(ALGOS))
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/control_vs_sb3.json")
    parser.add_argument("--config", action="append", default=[], metavar="ALGO=PATH",
                        help="our config for ALGO instead of configs/control/<env>_<algo>.yaml (repeatable)")
    args = parser.parse_args()
    overrides = dict(item.split("=", 1) for item in args.config if "=" in item)
    if len(overrides) != len(args.config) or not set(overrides) <= set(ALGOS):
        parser.error(f"--config takes ALGO=PATH with ALGO one of {', '.join(ALGOS)}")

    import torch

    from cli.config import load_yaml

    torch.set_num_threads(1)
    report: dict = {"load_average_start": os.getloadavg(), "seeds": args.seeds, "algos": {}}
    print(f"{'algo':<5} {'side':<5} {'seed':>4} {'solved':>6} {'env steps':>9} {'env calls':>9} {'seconds':>8}  evals",
          flush=True)
    for algo in args.algos:
        env_id = ALGOS[algo]
        config = Path(overrides[algo]).resolve() if algo in overrides else \
            ROOT / "configs/control" / f"{env_id.split('-')[0].lower()}_{algo}.yaml"
        vectorization = load_yaml(config).get("vectorization", "sync")
        runs: dict[str, list[dict]] = {"ours": [], "sb3": []}
        for seed in args.seeds:
            for side in ("ours", "sb3"):
                r = run_ours(algo, config, seed) if side == "ours" else run_sb3(algo, seed, vectorization)
                r["seed"] = seed
                runs[side].append(r)
                steps = "-" if r["steps"] is None else str(r["steps"])
                calls = "-" if r["env_calls"] is None else str(r["env_calls"])
                secs = "-" if r["seconds"] is None else f"{r['seconds']:.2f}"
                print(f"{algo:<5} {side:<5} {seed:>4} {str(r['solved']):>6} {steps:>9} {calls:>9} {secs:>8}  "
                      f"{r['evals']}", flush=True)
        med = {side: {"steps": _median([r["steps"] for r in rs]), "env_calls": _median([r["env_calls"] for r in rs]),
                      "seconds": _median([r["seconds"] for r in rs]), "solved": sum(r["solved"] for r in rs)}
               for side, rs in runs.items()}
        ratio = None
        if None not in (med["ours"]["seconds"], med["sb3"]["seconds"]):
            ratio = {"env_steps": med["ours"]["steps"] / med["sb3"]["steps"],
                     "wall_clock": med["ours"]["seconds"] / med["sb3"]["seconds"]}
        shown = config.relative_to(ROOT) if config.is_relative_to(ROOT) else config
        report["algos"][algo] = {"env_id": env_id, "config": str(shown), "runs": runs,
                                 "median": med, "ratio": ratio}
        for side in ("ours", "sb3"):
            m = med[side]
            secs = None if m["seconds"] is None else round(m["seconds"], 2)
            print(f"  median {algo} {side:<4}: {m['steps']} env steps ({m['env_calls']} env calls), {secs} s "
                  f"({m['solved']}/{len(args.seeds)} solved)")
        if ratio is not None:
            print(f"  ratio {algo} ours/SB3: env steps {ratio['env_steps']:.2f}, wall-clock {ratio['wall_clock']:.2f}",
                  flush=True)
    report["load_average_end"] = os.getloadavg()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1) + "\n")
    print(f"\nload average {report['load_average_start']} -> {report['load_average_end']}; wrote {args.out}")
    print(f"{'algo':<5} {'wall-clock ours/SB3':>20} {'env steps ours/SB3':>19}")
    for algo, r in report["algos"].items():
        rt = r["ratio"]
        wall = "-" if rt is None else f"{rt['wall_clock']:.2f}"
        steps = "-" if rt is None else f"{rt['env_steps']:.2f}"
        print(f"{algo:<5} {wall:>20} {steps:>19}")


if __name__ == "__main__":
    main()
