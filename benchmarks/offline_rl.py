"""Offline RL on CartPole-v1: behaviour cloning vs IQL vs CQL trained on the same medium/random mixture,
over several seeds, each evaluated online.

    .venv/bin/python benchmarks/offline_rl.py [--out runs/offline_bench] [--seeds 0 1 2] [--steps 6000]

Protocol:

1. Behaviour policies, all our own: PPO (`rlhf control`, configs/control/cartpole_ppo.yaml) trained for
   100k env steps is the *expert*; its periodic checkpoint (every 8192 env steps) at or after
   ``--medium_steps`` is the *medium* policy; a uniform random policy is *random*. The PPO run is
   reused when it exists.
2. Data set: ``--medium_episodes`` episodes of the medium policy (its actions SAMPLED from pi, as it
   acted in training) plus ``--random_episodes`` random episodes, one Minari data set
   ``cartpole/medium-random-v0``.
3. For each seed, BC, IQL and CQL are fitted to that data set for ``--steps`` gradient steps with the same
   networks, batch and learning rate (``--config``, configs/offline/cartpole_iql.yaml, with algo swapped),
   never touching the environment; the score is the FINAL policy's mean return over ``--eval_episodes``
   deterministic online episodes (no selection of the best evaluation: that would use online data).
4. The table gives each seed's three scores next to the data set's own mean return and the online
   agents' (expert and medium PPO, deterministic, same episodes).

Writes ``benchmarks/results/offline_rl.json`` and prints the Markdown table.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

ALGOS = ("bc", "iql", "cql")


def ppo_run(out: Path, total_env_steps: int, config: str) -> Path:
    """Train (or reuse) a PPO CartPole agent that keeps a checkpoint every 8192 env steps; returns its run
    directory."""
    from cli.config import resolve_config
    from rl_core.control.config import ControlConfig
    from rl_core.control.train import train_control

    if (out / "summary.json").is_file():
        return out
    cfg = resolve_config(ControlConfig, str(ROOT / config), argparse.Namespace())
    cfg = dataclasses.replace(cfg, output_dir=str(out), total_env_steps=total_env_steps, progress=False,
                              tensorboard=False, plot=False, checkpoint_every=8192, keep_checkpoints=1000)
    train_control(cfg)
    return out


def online_return(run: Path, episodes: int, seed: int) -> float:
    """Deterministic mean return of a PPO checkpoint (or run's final agent) on ``episodes`` seeded episodes."""
    import numpy as np

    from rl_core.control.offline import load_control_policy
    from rl_core.control.rollout import make_vec_env

    act = load_control_policy(str(run), "CartPole-v1", sample=False, seed=seed)
    env = make_vec_env("CartPole-v1", 1).envs[0]
    returns = []
    for k in range(episodes):
        obs, _ = env.reset(seed=seed + 1_000_003 + k)  # the offline agents' evaluation seeds
        done, total = False, 0.0
        while not done:
            obs, r, terminated, truncated, _ = env.step(act(obs))
            total += float(r)
            done = terminated or truncated
        returns.append(total)
    env.close()
    return float(np.mean(returns))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="runs/offline_bench")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--steps", type=int, default=6_000, help="gradient steps per offline run")
    p.add_argument("--config", default="configs/offline/cartpole_iql.yaml", help="offline config (algo swapped)")
    p.add_argument("--ppo_config", default="configs/control/cartpole_ppo.yaml")
    p.add_argument("--expert_steps", type=int, default=100_000)
    p.add_argument("--medium_steps", type=int, default=16_384)
    p.add_argument("--medium_episodes", type=int, default=100)
    p.add_argument("--random_episodes", type=int, default=500)
    p.add_argument("--eval_episodes", type=int, default=20)
    p.add_argument("--no_table", action="store_true", help="train the runs only (e.g. one seed per process, "
                   "then one call with every seed prints the table from the saved summaries)")
    args = p.parse_args()

    import torch

    from cli.config import resolve_config
    from rl_core.control.offline import run_offline
    from rl_core.control.offline_config import OfflineConfig

    torch.set_num_threads(1)
    out = (ROOT / args.out).resolve()
    datasets = out / "datasets"
    dataset = "cartpole/medium-random-v0"

    # 1. behaviour policies
    t0 = time.perf_counter()
    expert = ppo_run(out / "ppo_expert", args.expert_steps, args.ppo_config)
    periodic = sorted((expert / "checkpoints").glob("step_*.pt"))
    medium = next(p for p in periodic if int(p.stem.split("_")[1]) >= args.medium_steps)
    print(f"# PPO expert and medium ready ({time.perf_counter() - t0:.0f}s)", file=sys.stderr, flush=True)

    # 2. the data set
    base = resolve_config(OfflineConfig, str(ROOT / args.config), argparse.Namespace())
    collect_summary = out / "collect" / "summary.json"
    if not collect_summary.is_file():
        run_offline(dataclasses.replace(base, mode="collect", output_dir=str(out / "collect"),
                                        datasets_dir=str(datasets), dataset=dataset, seed=0,
                                        sources=[str(medium), "random"],
                                        source_episodes=[args.medium_episodes, args.random_episodes]))
    collected = json.loads(collect_summary.read_text())

    # 3. the offline agents (seeds interleaved so that the machine's load hits every algorithm alike)
    results: dict[str, dict[int, dict]] = {a: {} for a in ALGOS}
    for seed in args.seeds:
        for algo in ALGOS:
            run_dir = out / f"{algo}_seed{seed}"
            if (run_dir / "summary.json").is_file() and json.loads((run_dir / "summary.json").read_text()).get(
                    "steps") == args.steps:
                summary = json.loads((run_dir / "summary.json").read_text())
            else:
                cfg = dataclasses.replace(base, mode="train", algo=algo, seed=seed, steps=args.steps,
                                          output_dir=str(run_dir), datasets_dir=str(datasets), dataset=dataset,
                                          eval_episodes=args.eval_episodes, eval_every=0)
                run_dir.mkdir(parents=True, exist_ok=True)
                summary = run_offline(cfg)
            results[algo][seed] = summary
            print(f"# {algo} seed {seed}: {summary['final_eval_mean_return']:.1f} ({summary['train_s']:.0f}s)",
                  file=sys.stderr, flush=True)

    if args.no_table:
        return
    # 4. the table
    agents = {"expert": online_return(expert, args.eval_episodes, 0),
              "medium": online_return(medium, args.eval_episodes, 0)}
    sources = {s["source"]: s for s in collected["sources"]}
    lines = [f"CartPole-v1, data set {dataset}: {collected['episodes']} episodes, {collected['steps']} transitions, "
             f"mean return {collected['mean_return']:.1f} (medium PPO sampled: "
             f"{sources[str(medium)]['mean_return']:.1f}, random: {sources['random']['mean_return']:.1f}); online "
             f"PPO agents, deterministic, {args.eval_episodes} episodes: expert {agents['expert']:.1f}, medium "
             f"({medium.name}) {agents['medium']:.1f}. {args.steps} gradient steps; final policy, {args.eval_episodes} "
             "deterministic online episodes.", "",
             "| seed | data set mean return | BC | IQL | CQL | IQL > BC | CQL > BC |",
             "|---:|---:|---:|---:|---:|:---:|:---:|"]
    wins = {"iql": 0, "cql": 0}
    for seed in args.seeds:
        r = {a: results[a][seed]["final_eval_mean_return"] for a in ALGOS}
        for a in wins:
            wins[a] += r[a] > r["bc"]
        lines.append(f"| {seed} | {collected['mean_return']:.1f} | {r['bc']:.1f} | {r['iql']:.1f} | {r['cql']:.1f} "
                     f"| {'yes' if r['iql'] > r['bc'] else 'no'} | {'yes' if r['cql'] > r['bc'] else 'no'} |")
    med = {a: statistics.median(results[a][s]["final_eval_mean_return"] for s in args.seeds) for a in ALGOS}
    lines.append(f"| median | | {med['bc']:.1f} | {med['iql']:.1f} | {med['cql']:.1f} | "
                 f"{wins['iql']}/{len(args.seeds)} | {wins['cql']}/{len(args.seeds)} |")
    table = "\n".join(lines)
    print(table)
    record = {"dataset": collected, "online_agents": agents, "args": vars(args), "table": table,
              "runs": {a: {str(s): {k: v for k, v in results[a][s].items() if k != "evals"} for s in args.seeds}
                       for a in ALGOS}}
    path = ROOT / "benchmarks" / "results" / "offline_rl.json"
    path.write_text(json.dumps(record, indent=1))
    print(f"# wrote {path.relative_to(ROOT)}", file=sys.stderr)


if __name__ == "__main__":
    main()
