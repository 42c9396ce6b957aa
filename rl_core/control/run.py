"""What the on-policy loop (train.py) and the off-policy loop (offpolicy_train.py) share: the run's
state record, evaluation, the summary, checkpoint files, the non-finite counter and the learning curve.

A checkpoint is one ``torch.save`` file ``checkpoints/step_<env_steps>.pt`` holding a payload dict
built by the loop (networks, optimisers, replay buffer, normaliser, pickled envs, every RNG) plus
the config and the run state; its manifest ``step_<N>.json`` (size and sha256, written after the
file) tells a complete file from a damaged one on resume.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from rl_core.control.config import ControlConfig
from rl_core.control.rollout import evaluate_episodes
from rl_core.infra.config import UserError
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
FORMAT = "rlhf.control/1"
MAX_CONSECUTIVE_NONFINITE = 10


def new_state(cfg: ControlConfig) -> dict[str, Any]:
    """The run's bookkeeping, checkpointed as it is."""
    return {"env_steps": 0, "iteration": 0, "evals": [], "kl_coef": cfg.kl_coef, "solved": None,
            "train_s": 0.0, "eval_s": 0.0, "next_eval": cfg.eval_every or math.inf,
            "next_checkpoint": cfg.checkpoint_every or math.inf, "next_log": cfg.log_every,
            "grad_steps": 0}


def restore_rngs(rng: dict[str, Any], gens: dict[str, torch.Generator]) -> None:
    for name, gen in gens.items():
        gen.set_state(rng[name])
    torch.set_rng_state(rng["torch"])
    np.random.set_state(rng["numpy"])


def rng_state(gens: dict[str, torch.Generator]) -> dict[str, Any]:
    return {**{name: g.get_state() for name, g in gens.items()}, "torch": torch.get_rng_state(),
            "numpy": np.random.get_state()}


def resume_or_start(out: Path, resume: bool) -> dict[str, Any] | None:
    """The checkpoint to resume from (loaded), or None after clearing stale periodic checkpoints."""
    path = usable_checkpoint(out) if resume else None
    if path is not None:
        ckpt = load_checkpoint(path)
        print(f"resuming from {path} at env step {ckpt['state']['env_steps']}", file=sys.stderr)
        return ckpt
    if resume:
        print(f"--resume: no checkpoint in {out / CHECKPOINT_DIR}; starting from scratch", file=sys.stderr)
    for stale in (out / CHECKPOINT_DIR).glob("step_*.pt"):  # a fresh run must not resume another's
        stale.unlink()
    return None


class NonFiniteCounter:
    """Skips (or, ``on_nonfinite: stop``, stops at) a non-finite update; stops after
    ``MAX_CONSECUTIVE_NONFINITE`` in a row whatever the setting. When the environment itself has returned
    non-finite observations or rewards, the error names it as the source."""

    def __init__(self, cfg: ControlConfig, env_nonfinite: Callable[[], int]):
        self.cfg, self.env_nonfinite = cfg, env_nonfinite
        self.skipped, self.in_a_row = 0, 0

    def ok(self) -> None:
        self.in_a_row = 0

    def nonfinite(self, what: str, where: str) -> None:
        self.skipped += 1
        self.in_a_row += 1
        bad_env = self.env_nonfinite()
        source = (f"; the environment {self.cfg.env_id} returned non-finite observations or rewards "
                  f"({bad_env} steps so far): it is the source" if bad_env else "")
        if self.cfg.on_nonfinite == "stop" or self.in_a_row >= MAX_CONSECUTIVE_NONFINITE:
            many = f"{self.in_a_row} non-finite updates in a row, the last" if self.in_a_row > 1 else "non-finite"
            raise UserError(f"control: {many} {what} at {where}{source}"
                            + ("" if bad_env else "; lower lr or set on_nonfinite: skip"))
        print(f"warning: control: non-finite {what} at {where}; update skipped{source}", file=sys.stderr, flush=True)


def run_evaluation(policy: Callable[[np.ndarray], np.ndarray], eval_envs: Any, cfg: ControlConfig,
                   state: dict[str, Any]) -> dict[str, Any]:
    """Deterministic evaluation; records it in ``state`` (history, first solve) and returns eval/* metrics.
    Episodes are seeded by the evaluation's index, so a resumed run evaluates on the same episodes."""
    t0 = time.perf_counter()
    index = len(state["evals"])
    returns, lengths = evaluate_episodes(policy, eval_envs, seed=cfg.seed + EVAL_SEED_OFFSET + index * cfg.eval_episodes)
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
def save_checkpoint(out: Path, cfg: ControlConfig, payload: dict[str, Any], state: dict[str, Any],
                    modules: dict[str, torch.nn.Module]) -> Path:
    """Write checkpoints/step_<env_steps>.pt atomically and prune to the newest ``keep_checkpoints``.
    ``modules`` are checked for non-finite parameters first (a NaN is never checkpointed)."""
    for module_name, module in modules.items():
        for name, p in module.state_dict().items():
            if p.is_floating_point() and not torch.isfinite(p).all():
                raise UserError(f"control: parameter {module_name}.{name} is non-finite at env step "
                                f"{state['env_steps']}; checkpoint not written")
    ckpt = {"format": FORMAT, "config": dataclasses.asdict(cfg), **payload, "state": copy.deepcopy(state)}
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
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise UserError(f"{path} is not an `rlhf control` checkpoint")
    return ckpt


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
        ax.plot(*zip(*train), color="tab:blue", alpha=0.35, lw=1, label="train episodes (mean per row)")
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


# ------------------------------------------------------------------- the loops' common tail
class Session:
    """The end of every iteration and the end of the run, shared by both loops: evaluate when due, log the
    row, checkpoint when due, honour SIGINT/SIGTERM (checkpoint, then stop), and finish (last evaluation,
    final checkpoint, summary, plot).

    ``policy()`` returns the current deterministic numpy policy; ``payload()`` the checkpoint payload;
    ``modules`` the networks whose parameters must be finite in a checkpoint.
    """

    def __init__(self, cfg: ControlConfig, out: Path, state: dict[str, Any], eval_envs: Any,
                 policy: Callable[[], Callable[[np.ndarray], np.ndarray]], payload: Callable[[], dict[str, Any]],
                 modules: dict[str, torch.nn.Module], resumed: bool):
        from tqdm.auto import tqdm

        self.cfg, self.out, self.state, self.eval_envs = cfg, out, state, eval_envs
        self.policy, self.payload, self.modules = policy, payload, modules
        self.logger = MetricsLogger(out, tensorboard=cfg.tensorboard,
                                    truncate_after_step=state["env_steps"] if resumed else None)
        self.bar = tqdm(total=cfg.total_env_steps, initial=min(state["env_steps"], cfg.total_env_steps),
                        disable=not cfg.progress, unit="step", dynamic_ncols=True, file=sys.stderr)
        self.signals = StopSignals("control").install()  # SIGINT/SIGTERM: checkpoint after this update, then stop

    @property
    def running(self) -> bool:
        s = self.state
        return s["env_steps"] < self.cfg.total_env_steps and not (self.cfg.stop_on_solve and s["solved"])

    def save(self) -> Path:
        return save_checkpoint(self.out, self.cfg, self.payload(), self.state, self.modules)

    def end_iteration(self, row: dict[str, Any] | None) -> None:
        """Evaluate (time kept apart from training time), log ``row`` (None: no row due), checkpoint."""
        state, cfg = self.state, self.cfg
        env_steps = state["env_steps"]
        self.bar.update(min(env_steps, cfg.total_env_steps) - self.bar.n)
        if env_steps >= state["next_eval"]:
            row = {} if row is None else row
            row.update(run_evaluation(self.policy(), self.eval_envs, cfg, state))
            while state["next_eval"] <= env_steps:
                state["next_eval"] += cfg.eval_every
            self.bar.set_postfix(eval=f"{row['eval/mean_return']:.1f}")
        if row is not None:
            row["time/train_s"], row["time/elapsed_s"] = state["train_s"], state["train_s"] + state["eval_s"]
            self.logger.log(row, step=env_steps)
        saved = env_steps >= state["next_checkpoint"]
        if saved:
            while state["next_checkpoint"] <= env_steps:
                state["next_checkpoint"] += cfg.checkpoint_every
            self.save()
        if self.signals.requested:
            path = self.save() if not saved else latest_checkpoint(self.out)
            self.signals.restore()
            self.bar.close()
            raise StopRequested(f"control: stopped by {self.signals.name} at env step {env_steps}; checkpoint "
                                f"{path} saved; continue with --resume", self.signals.signum)

    def finish(self, closing: list[Any]) -> dict[str, Any]:
        """A last evaluation if the last update was not evaluated, the final checkpoint, summary and plot."""
        import shutil

        state, cfg = self.state, self.cfg
        self.signals.restore()
        if not state["evals"] or state["evals"][-1]["env_steps"] != state["env_steps"]:
            row = run_evaluation(self.policy(), self.eval_envs, cfg, state)
            row["time/train_s"], row["time/elapsed_s"] = state["train_s"], state["train_s"] + state["eval_s"]
            self.logger.log(row, step=state["env_steps"])
        shutil.copyfile(self.save(), self.out / FINAL_CHECKPOINT)
        self.bar.close()
        self.logger.close()
        for env in (*closing, self.eval_envs):
            env.close()
        summary = make_summary(cfg, state)
        write_json(self.out / SUMMARY_FILE, summary)
        if cfg.plot:
            plot_learning_curve(self.out, cfg)
        return summary
