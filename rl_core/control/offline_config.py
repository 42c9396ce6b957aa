"""OfflineConfig: every knob of `rlhf offline`, declared once (type, default, one-line help).

Two modes: ``collect`` records a data set in Minari's format by running policies (random, or the
project's own `rlhf control` checkpoints) in the environment; ``train`` fits BC, IQL or CQL to a
recorded data set without touching the environment, evaluating online every ``eval_every`` steps.

Stdlib only: the CLI imports this module to build ``--help`` without loading torch or gymnasium.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from rl_core.infra.config import check, check_positive, check_range, option

Algo = Literal["bc", "iql", "cql"]


@dataclass
class OfflineConfig:
    # ---- run
    mode: Literal["collect", "train"] = option("train", "collect: record a data set; train: fit algo to a data set")
    env_id: str = option("CartPole-v1", "Gymnasium environment id (collect: where the data come from; train: where "
                                        "the agent is evaluated)")
    output_dir: str = option("runs/offline/run", "run directory (never datasets_dir or above it): config.yaml, "
                                                 "summary.json (+ train: metrics.jsonl, checkpoint.pt, learning_curve.png)")
    seed: int = option(0, "seed of torch, minibatch sampling, the collected episodes and the evaluation episodes")
    torch_threads: int = option(1, "torch intra-op threads (1 is fastest for tiny MLPs)")
    datasets_dir: str = option("runs/offline/datasets", "root of the local Minari data sets "
                                                        "(MINARI_DATASETS_PATH while this command runs)")
    dataset: str = option("cartpole/medium-random-v0", "Minari data set id 'namespace/name-vN' under datasets_dir "
                                                       "(collect: written; train: read)")

    # ---- collect
    sources: list[str] = option(["random"], "collect: the behaviour policies, each 'random' or an `rlhf control` "
                                            "checkpoint file or run directory")
    source_episodes: list[int] = option([100], "collect: episodes to record from each source (same length as sources)")
    sample_actions: bool = option(True, "collect: sample the checkpoints' stochastic policies (false: their argmax)")

    # ---- train
    algo: Algo = option("iql", "bc (behaviour cloning) | iql (implicit Q-learning) | cql (conservative Q-learning, "
                               "Discrete actions)")
    steps: int = option(20_000, "gradient steps")
    batch_size: int = option(256, "transitions per gradient step, sampled uniformly from the data set")
    lr: float = option(3e-4, "Adam learning rate (every network)")
    hidden_sizes: list[int] = option([256, 256], "hidden layer widths of every MLP")
    gamma: float = option(0.99, "discount")
    tau: float = option(0.005, "Polyak rate of the target Q networks")
    expectile: float = option(0.7, "iql: expectile tau of the value loss (0.5: mean; -> 1: max over the data)")
    inverse_temperature: float = option(3.0, "iql: advantage weight exp(inverse_temperature * A) (0: BC)")
    max_weight: float = option(100.0, "iql: cap on the advantage weights")
    cql_alpha: float = option(1.0, "cql: coefficient of the conservative penalty")
    normalize_obs: bool = option(True, "standardise observations with the data set's mean and std (saved)")

    # ---- evaluation, logging
    eval_every: int = option(2_000, "evaluate online every this many gradient steps (0: only at the end)")
    eval_episodes: int = option(10, "deterministic online evaluation episodes")
    log_every: int = option(500, "write a metrics row every this many gradient steps")
    plot: bool = option(True, "write learning_curve.png at the end")

    def __post_init__(self) -> None:
        check(bool(self.env_id.strip()), "env_id must not be empty")
        check(self.dataset.count("/") == 1 and "-v" in self.dataset.split("/")[1],
              f"dataset must be a Minari id 'namespace/name-vN', got {self.dataset!r}")
        check_positive(self, "torch_threads", "steps", "batch_size", "lr", "tau", "eval_episodes", "log_every",
                       "max_weight")
        check_positive(self, "eval_every", "inverse_temperature", "cql_alpha", allow_zero=True)
        check_range(self, "gamma", 0.0, 1.0)
        check_range(self, "tau", 0.0, 1.0)
        check(0.0 < self.expectile < 1.0, f"expectile must be in (0, 1), got {self.expectile!r}")
        check(len(self.hidden_sizes) > 0 and all(h > 0 for h in self.hidden_sizes),
              f"hidden_sizes must be a non-empty list of positive widths, got {self.hidden_sizes!r}")
        if self.mode == "collect":
            check(len(self.sources) > 0, "sources must not be empty")
            check(len(self.source_episodes) == len(self.sources),
                  f"source_episodes needs one count per source ({len(self.sources)}), got {self.source_episodes}")
            check(all(n > 0 for n in self.source_episodes), f"source_episodes must be > 0, got {self.source_episodes}")
