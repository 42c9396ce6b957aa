"""TabularConfig: every knob of `rlhf tabular`, declared once (type, default, one-line help).

Stdlib only: the CLI imports this module to build ``--help`` without loading numpy or gymnasium.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from rl_core.infra.config import check, check_positive, check_range, option

DP_METHODS = ("policy_evaluation", "policy_iteration", "value_iteration")
EVALUATION_METHODS = ("mc_first_visit", "mc_every_visit", "td0")
CONTROL_METHODS = ("sarsa", "q_learning")
METHODS = DP_METHODS + EVALUATION_METHODS + CONTROL_METHODS


@dataclass
class TabularConfig:
    # ---- run
    env_id: str = option("FrozenLake-v1", "toy-text Gymnasium environment with a transition table "
                                          "(FrozenLake-v1, FrozenLake8x8-v1, Taxi-v4, CliffWalking-v1)")
    is_slippery: bool | None = option(None, "FrozenLake / CliffWalking: slippery dynamics (null: the env's default)")
    output_dir: str = option("runs/tabular", "run directory: config.yaml, summary.json, tables.npz, "
                                             "error_vs_samples.png")
    seed: int = option(0, "seed of the sample-based methods (same seed, same run)")
    gamma: float = option(0.99, "discount")
    methods: list[str] = option(list(METHODS), "which methods to run: " + ", ".join(METHODS))

    # ---- dynamic programming
    dp_tol: float = option(1e-10, "iterative evaluation / value iteration stop when ||V - V_fixed||_inf < dp_tol")

    # ---- sample-based evaluation (MC, TD(0)) of a fixed policy against its exact values
    eval_policy: Literal["uniform", "optimal"] = option(
        "uniform", "the policy MC and TD(0) evaluate: uniform random, or the optimal policy from policy iteration")
    eval_episodes: int = option(3000, "episodes of MC / TD(0) evaluation")
    eval_max_episode_steps: int = option(10_000, "cut evaluation episodes after this many steps (0: never); far "
                                                 "beyond the discount's horizon, so the returns are the infinite-"
                                                 "horizon ones DP computes")
    record_at: list[int] = option([10, 30, 100, 300, 1000, 3000, 10_000, 30_000],
                                  "episode counts at which the estimates' error is measured (those <= the run's)")
    td_alpha: float = option(1.0, "TD(0) step size alpha (the n-th update of a state uses alpha / n^td_alpha_power)")
    td_alpha_power: float = option(0.6, "TD(0) step-size decay power (0: constant; (0.5, 1]: Robbins-Monro)")

    # ---- control (SARSA, Q-learning)
    control_episodes: int = option(500, "episodes of SARSA / Q-learning")
    max_episode_steps: int | None = option(100, "time limit of control episodes (null: the env's own, 0: none); "
                                                "a cut episode bootstraps from its last state")
    alpha: float = option(0.5, "SARSA / Q-learning step size")
    alpha_power: float = option(0.0, "step-size decay power (the n-th update of (s, a) uses alpha / n^power)")
    epsilon_start: float = option(1.0, "epsilon-greedy exploration at the first episode")
    epsilon_end: float = option(0.0, "epsilon after epsilon_decay_episodes (linear in between)")
    epsilon_decay_episodes: int = option(400, "episodes over which epsilon goes from epsilon_start to epsilon_end")
    q_init: float = option(0.0, "initial Q values; above every true value (optimistic) explores without epsilon")

    plot: bool = option(True, "write error_vs_samples.png")

    def __post_init__(self) -> None:
        check(bool(self.env_id.strip()), "env_id must not be empty")
        check_range(self, "gamma", 0.0, 1.0)
        check_positive(self, "dp_tol", "eval_episodes", "control_episodes", "td_alpha", "alpha")
        check_positive(self, "eval_max_episode_steps", "epsilon_decay_episodes", "td_alpha_power", "alpha_power",
                       allow_zero=True)
        check_range(self, "epsilon_start", 0.0, 1.0)
        check_range(self, "epsilon_end", 0.0, 1.0)
        check(self.max_episode_steps is None or self.max_episode_steps >= 0,
              f"max_episode_steps must be >= 0 or null, got {self.max_episode_steps!r}")
        check(len(self.methods) > 0, "methods must not be empty")
        for m in self.methods:
            if m not in METHODS:
                import difflib

                close = difflib.get_close_matches(m, METHODS, n=1)
                hint = f"; did you mean '{close[0]}'?" if close else f"; choose from {', '.join(METHODS)}"
                check(False, f"methods: unknown method '{m}'{hint}")
        check(all(n > 0 for n in self.record_at), f"record_at must hold positive episode counts, got {self.record_at}")

    @property
    def env_label(self) -> str:
        return self.env_id + ("" if self.is_slippery is None else f" (is_slippery={self.is_slippery})")
