"""``rlhf task <name>``: write an embedded task's data files and tokenizer to ``output_dir``.

The files are a pure function of the config (seed and counts): running the command twice gives
byte-identical files, so a task directory can always be regenerated instead of shipped.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

from rl_core.infra.config import check_positive, option


@dataclass
class TaskConfig:
    """Which task to write, where, and how much of each split."""

    name: Literal["sentiment"] = option("sentiment", "the embedded task (positional: `rlhf task sentiment`)")
    output_dir: str = option("runs/sentiment/task", "directory for the data files, tokenizer/ and task.json")
    seed: int = option(0, "seed of every split (each split draws from its own stream)")
    n_corpus: int = option(20000, "pretraining documents (corpus_train.jsonl; corpus_test gets 5% as many)")
    n_sft_train: int = option(4000, "prompt/completion demonstrations for SFT (sft_train.jsonl)")
    n_sft_test: int = option(500, "held-out demonstrations (sft_test.jsonl)")
    n_rl_train: int = option(1000, "RL / preference prompts (rl_prompts_train.jsonl)")
    n_rl_test: int = option(200, "held-out evaluation prompts (rl_prompts_test.jsonl)")

    def __post_init__(self) -> None:
        check_positive(self, "n_corpus", "n_sft_train", "n_sft_test", "n_rl_train", "n_rl_test")


def write_task_files(cfg: TaskConfig, resume: bool = False) -> dict[str, str]:
    """Write the task; returns name -> path. ``resume`` changes nothing (the files are deterministic)."""
    import sys

    if cfg.name == "sentiment":
        from rlhf.tasks.sentiment import write_task  # a task's module loads only when that task is written
    else:  # unreachable through the typed config; kept for direct callers
        raise ValueError(f"unknown task {cfg.name!r}")
    paths: dict[str, Any] = write_task(cfg.output_dir, seed=cfg.seed, n_corpus=cfg.n_corpus, n_sft_train=cfg.n_sft_train,
                                       n_sft_test=cfg.n_sft_test, n_rl_train=cfg.n_rl_train, n_rl_test=cfg.n_rl_test)
    for name, path in paths.items():
        print(f"{name}: {path}", file=sys.stderr)
    return paths
