"""Our PPO (`rlhf control`) vs Stable-Baselines3 PPO on CartPole-v1: env steps and wall-clock seconds
to the first deterministic evaluation with mean return >= 475.

    .venv/bin/python benchmarks/control_ppo_vs_sb3.py [--seeds 1 2 3] [--config configs/control/cartpole_ppo.yaml]

Protocol (identical for both sides):

* Ours runs ``train_control`` on ``--config`` (our own tuned config); SB3 runs ``PPO("MlpPolicy")`` on
  its rl-zoo hyperparameters for CartPole-v1 (8 envs, n_steps 32, batch 256, 20 epochs, gamma 0.98,
  gae_lambda 0.8, linear lr 1e-3, linear clip 0.2, ent_coef 0.0, 1e5 steps).
* Evaluation: 10 deterministic episodes (argmax action) on a separate eval env every 8192 env steps,
  at the first rollout boundary at or after each multiple of 8192 (after that update: SB3's callback
  evaluates in ``on_rollout_start``, i.e. after ``train()``), plus once at the end. The eval env and
  its per-evaluation seeds are the SAME for both sides: ``make_vec_env(env_id, 10, <our config's
  vectorization>)`` reset with ``seed + 1_000_003 + 10 * k`` for the k-th evaluation.
* Time: seconds of training only -- the time spent in evaluations is EXCLUDED on both sides (each side
  subtracts its own evaluation time), as is setup (imports, env and model construction).
* Both sides: ``torch.set_num_threads(1)``, CPU; each stops at its first evaluation >= 475 (or at
  1e5 env steps). Seeds are interleaved (ours seed 1, SB3 seed 1, ours seed 2, ...) to share the
  machine's noise.

Prints one line per run, then the per-side medians and the ratios ours / SB3.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

THRESHOLD = 475.0
EVAL_EVERY = 8192
EVAL_EPISODES = 10
TOTAL_STEPS = 100_000


def run_ours(config: Path, seed: int) -> dict:
    from cli.config import build_config, load_yaml
    from rl_core.control.config import ControlConfig
    from rl_core.control.train import train_control

    with tempfile.TemporaryDirectory() as tmp:
        data = {**load_yaml(config), "seed": seed, "output_dir": tmp, "eval_every": EVAL_EVERY,
                "eval_episodes": EVAL_EPISODES, "solve_threshold": THRESHOLD, "stop_on_solve": True,
                "total_env_steps": TOTAL_STEPS, "torch_threads": 1, "tensorboard": False, "progress": False,
                "plot": False, "checkpoint_every": 0}
        cfg = build_config(ControlConfig, data)
        summary = train_control(cfg)
    return {"solved": summary["solved"], "steps": summary["steps_to_threshold"],
            "seconds": summary["train_s_to_threshold"], "final_steps": summary["env_steps"],
            "evals": [round(e["mean_return"], 1) for e in summary["evals"]]}


def run_sb3(seed: int, vectorization: str) -> dict:
    import numpy as np
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env as sb3_make_vec_env

    from rl_core.control.rollout import evaluate_episodes, make_vec_env
    from rl_core.control.train import EVAL_SEED_OFFSET

    def linear(start: float):
        return lambda progress_remaining: progress_remaining * start

    class EvalEvery(BaseCallback):
        """Evaluate after each update once num_timesteps crosses a multiple of EVAL_EVERY; stop at 475."""

        def __init__(self) -> None:
            super().__init__()
            self.eval_envs = make_vec_env("CartPole-v1", EVAL_EPISODES, vectorization)
            self.next_eval, self.evals, self.eval_s, self.solved = EVAL_EVERY, [], 0.0, None

        def _policy(self, obs: np.ndarray) -> np.ndarray:
            return self.model.predict(obs, deterministic=True)[0]

        def _evaluate(self) -> None:
            t0 = time.perf_counter()
            returns, _ = evaluate_episodes(self._policy, self.eval_envs,
                                           seed=seed + EVAL_SEED_OFFSET + len(self.evals) * EVAL_EPISODES)
            self.eval_s += time.perf_counter() - t0
            mean = float(np.mean(returns))
            self.evals.append((self.num_timesteps, mean))
            if self.solved is None and mean >= THRESHOLD:
                train_s = time.perf_counter() - self.t_start - self.eval_s
                self.solved = (self.num_timesteps, train_s)

        def _on_training_start(self) -> None:
            self.t_start = time.perf_counter()

        def _on_rollout_start(self) -> None:  # after the previous train(): the policy saw every step
            if self.num_timesteps >= self.next_eval:
                self._evaluate()
                while self.next_eval <= self.num_timesteps:
                    self.next_eval += EVAL_EVERY

        def _on_step(self) -> bool:
            return self.solved is None

        def _on_training_end(self) -> None:
            if self.solved is None and (not self.evals or self.evals[-1][0] != self.num_timesteps):
                self._evaluate()

    env = sb3_make_vec_env("CartPole-v1", n_envs=8, seed=seed)
    model = PPO("MlpPolicy", env, n_steps=32, batch_size=256, n_epochs=20, gamma=0.98, gae_lambda=0.8,
                learning_rate=linear(1e-3), clip_range=linear(0.2), ent_coef=0.0, seed=seed, device="cpu",
                verbose=0)
    callback = EvalEvery()
    torch.set_num_threads(1)
    model.learn(total_timesteps=TOTAL_STEPS, callback=callback)
    env.close()
    solved = callback.solved
    return {"solved": solved is not None, "steps": None if solved is None else solved[0],
            "seconds": None if solved is None else solved[1], "final_steps": model.num_timesteps,
            "evals": [round(m, 1) for _, m in callback.evals]}


def _median(xs: list) -> float | None:
    xs = [x for x in xs if x is not None]
    return statistics.median(xs) if xs else None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument("--config", type=Path, default=ROOT / "configs/control/cartpole_ppo.yaml")
    args = parser.parse_args()

    import torch

    from cli.config import load_yaml

    torch.set_num_threads(1)
    vectorization = load_yaml(args.config).get("vectorization", "sync")
    results: dict[str, list[dict]] = {"ours": [], "sb3": []}
    print(f"CartPole-v1, threshold {THRESHOLD:g}, eval {EVAL_EPISODES} episodes every {EVAL_EVERY} steps; "
          f"ours: {args.config.relative_to(ROOT) if args.config.is_relative_to(ROOT) else args.config}")
    print(f"{'side':<5} {'seed':>4} {'solved':>6} {'env steps':>9} {'seconds':>8}  evals")
    for seed in args.seeds:
        for side in ("ours", "sb3"):
            r = run_ours(args.config, seed) if side == "ours" else run_sb3(seed, vectorization)
            results[side].append(r)
            steps = "-" if r["steps"] is None else str(r["steps"])
            secs = "-" if r["seconds"] is None else f"{r['seconds']:.2f}"
            print(f"{side:<5} {seed:>4} {str(r['solved']):>6} {steps:>9} {secs:>8}  {r['evals']}", flush=True)
    print()
    med = {side: (_median([r["steps"] for r in rs]), _median([r["seconds"] for r in rs]))
           for side, rs in results.items()}
    for side, (steps, secs) in med.items():
        solved = sum(r["solved"] for r in results[side])
        print(f"median {side:<4}: {steps} env steps, {secs if secs is None else round(secs, 2)} s "
              f"({solved}/{len(args.seeds)} solved)")
    if None not in (*med["ours"], *med["sb3"]):
        print(f"ratio ours/SB3: env steps {med['ours'][0] / med['sb3'][0]:.2f}, "
              f"wall-clock {med['ours'][1] / med['sb3'][1]:.2f}")


if __name__ == "__main__":
    main()
