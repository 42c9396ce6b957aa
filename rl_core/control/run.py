"""What the on-policy loop (train.py) and the off-policy loop (offpolicy_train.py) share: the run's
state record, evaluation, the summary, checkpoint files, the non-finite counter and the learning curve.

A checkpoint is a directory ``checkpoints/step-<env_steps>/`` of the shared checkpoint layer
(:mod:`rl_core.infra.checkpoint`: written aside, sealed by a manifest, renamed into place, rotated) holding
one ``torch.save`` file, ``state.pt``: a payload dict built by the loop (networks, optimisers, replay
buffer, normaliser, pickled envs, every RNG) plus the config and the run state.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import shutil
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import torch

from rl_core.control.config import ControlConfig
from rl_core.control.rollout import evaluate_episodes
from rl_core.infra.checkpoint import (
    CHECKPOINT_DIR,
    discard_partial,
    latest_checkpoint,
    usable_checkpoint,
    write_checkpoint,
)
from rl_core.infra.config import UserError
from rl_core.infra.guard import NonFiniteGuard, check_finite_parameters
from rl_core.infra.runs import SUMMARY_FILE, MetricsLogger, StopRequested, StopSignals, read_metrics, write_json

STATE_FILE = "state.pt"  # the one file inside a checkpoint directory
FINAL_CHECKPOINT = "checkpoint.pt"  # a copy of the last checkpoint's state file, for eval_only and users
CURVE_FILE = "learning_curve.png"
EVAL_SEED_OFFSET = 1_000_003  # evaluation episodes never share seeds with training envs
FORMAT = "rlhf.control/1"


@contextmanager
def flush_denormals() -> Iterator[None]:
    """Treat subnormal floats (|x| < 1.2e-38 in float32) as zero on this thread's CPU while training,
    then restore the previous mode.

    Why: Adam's moment estimates of weights whose gradient is exactly zero (a dead ReLU unit's
    weights) decay geometrically (``m *= beta1``, ``v *= beta2``) into the subnormal range, where
    x86 arithmetic takes a microcode slow path: on DQN's 256 x 256 network a quarter of Adam's state
    was subnormal after 10k env steps, and the fused Adam step averaged 0.75 ms over that run against
    0.11 ms flushed (on an all-subnormal state 3.2 ms against 0.18 ms).
    The values affected are below 1.2e-38, so the weight updates they feed (``lr * m / (sqrt(v) + eps)``
    with ``eps`` >= 1e-8) are below 1e-30, far under half an ulp of any weight above ~1e-23: adding
    them rounds to the same weight. The tests check that a run's parameters are bit-identical with
    and without this mode. (FTZ/DAZ is per thread: with ``torch_threads > 1`` intra-op worker
    threads keep IEEE subnormals.)
    """
    # probe the current mode (no getter exists): a subnormal survives a multiply unless flushed
    was_on = bool((torch.tensor([1e-40]) * 1.0).item() == 0.0)
    torch.set_flush_denormal(True)
    try:
        yield
    finally:
        torch.set_flush_denormal(was_on)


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


def nonfinite_guard(cfg: ControlConfig, env_nonfinite: Callable[[], int], update: str = "update"
                    ) -> tuple[NonFiniteGuard, Callable[[str, str], None]]:
    """The shared non-finite guard (skip, or stop under ``on_nonfinite: stop``; stop after
    ``MAX_CONSECUTIVE_NONFINITE`` in a row whatever the setting) and ``report(what, where)``, which calls it
    with a hint naming the environment as the source when the environment itself has returned non-finite
    observations or rewards (``env_nonfinite()`` counts those steps)."""
    guard = NonFiniteGuard("control", cfg.on_nonfinite, update=update)

    def report(what: str, where: str) -> None:
        bad = env_nonfinite()
        hint = (f"; the environment {cfg.env_id} returned non-finite observations or rewards ({bad} steps so "
                "far): it is the source" if bad else "")
        guard.skip_or_stop(what, where=where, hint=hint)

    return guard, report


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
        # calls of the vector env's step (the off-policy loop counts them; a rollout is n_steps of them): with a
        # NEXT_STEP env they include the reset-only steps that env_steps leaves out -- SB3's num_timesteps is this
        # times num_envs (its VecEnv resets within the ending step, so each of its calls is a transition)
        "vector_steps": state.get("vector_steps", state["iteration"] * cfg.n_steps),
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
    """Write ``checkpoints/step-<env_steps>/state.pt`` through the shared checkpoint layer (atomic rename,
    manifest last, the newest ``keep_checkpoints`` kept); returns the state file's path. ``modules`` are
    checked for non-finite parameters first (a NaN is never checkpointed)."""
    where = f"env step {state['env_steps']}"
    for module_name, module in modules.items():
        check_finite_parameters(((f"{module_name}.{n}", p) for n, p in module.state_dict().items()), "control",
                                where)
    ckpt = {"format": FORMAT, "config": dataclasses.asdict(cfg), **payload, "state": copy.deepcopy(state)}
    folder = write_checkpoint(out / CHECKPOINT_DIR, state["env_steps"], lambda d: torch.save(ckpt, d / STATE_FILE),
                              keep=cfg.keep_checkpoints, what="control")
    return folder / STATE_FILE


def resume_or_start(out: Path, resume: bool) -> dict[str, Any] | None:
    """The checkpoint to resume from (loaded), or None after clearing a previous run's checkpoints (a fresh
    run must not resume another's). Half-written temporary checkpoints are removed either way."""
    root = out / CHECKPOINT_DIR
    discard_partial(root)
    folder = usable_checkpoint(root) if resume else None
    if folder is not None:
        ckpt = load_checkpoint(folder / STATE_FILE)
        print(f"resuming from {folder} at env step {ckpt['state']['env_steps']}", file=sys.stderr)
        return ckpt
    if resume:
        print(f"--resume: no checkpoint in {root}; starting from scratch", file=sys.stderr)
    for stale in root.glob("step-*") if root.is_dir() else []:
        shutil.rmtree(stale, ignore_errors=True)
    return None


def find_checkpoint(path: Path) -> Path | None:
    """eval_only's source: a state file itself, a checkpoint directory, or a run directory (its final
    checkpoint.pt, else its newest periodic checkpoint)."""
    if path.is_file():
        return path
    for candidate in (path / STATE_FILE, path / FINAL_CHECKPOINT):
        if candidate.is_file():
            return candidate
    latest = latest_checkpoint(path / CHECKPOINT_DIR)
    return None if latest is None else latest / STATE_FILE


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
def plot_eval_curve(path: Path, evals: list[dict[str, Any]], *, eval_label: str, xlabel: str, ylabel: str,
                    title: str, hline: float | None = None, hline_label: str = "",
                    train: list[tuple[int, float]] | None = None) -> Path | None:
    """A learning-curve PNG: evaluation mean +- std (``evals``: metrics rows with ``eval/mean_return`` and
    ``eval/std_return``) against ``step``, optionally training returns and a horizontal reference line. Shared
    by the online loops (env steps, solve threshold) and the offline one (gradient steps, data-set return)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # plotting is a convenience, not a reason to fail a finished run
        print("matplotlib not installed: no learning curve", file=sys.stderr)
        return None
    fig, ax = plt.subplots(figsize=(7, 4), dpi=100)
    if train:
        ax.plot(*zip(*train), color="tab:blue", alpha=0.35, lw=1, label="train episodes (mean per row)")
    if evals:
        steps = np.array([r["step"] for r in evals])
        mean = np.array([r["eval/mean_return"] for r in evals])
        std = np.array([r["eval/std_return"] for r in evals])
        ax.plot(steps, mean, "o-", color="tab:orange", ms=3, label=eval_label)
        ax.fill_between(steps, mean - std, mean + std, color="tab:orange", alpha=0.2)
    if hline is not None:
        ax.axhline(hline, color="gray", ls="--", lw=1, label=hline_label)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_learning_curve(out: Path, cfg: ControlConfig) -> Path | None:
    """learning_curve.png: deterministic eval mean +- std and training episode returns vs env steps."""
    rows = read_metrics(out)
    return plot_eval_curve(
        out / CURVE_FILE, [r for r in rows if "eval/mean_return" in r],
        eval_label=f"eval ({cfg.eval_episodes} deterministic episodes)", xlabel="env steps", ylabel="episode return",
        title=f"{cfg.algo} on {cfg.env_id} (seed {cfg.seed})", hline=cfg.solve_threshold,
        hline_label="" if cfg.solve_threshold is None else f"threshold {cfg.solve_threshold:g}",
        train=[(r["step"], r["train/episode_return"]) for r in rows if "train/episode_return" in r])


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
            # the checkpoint directory either way (as the LM stages name theirs), not the state file inside it
            path = self.save().parent if not saved else latest_checkpoint(self.out / CHECKPOINT_DIR)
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
