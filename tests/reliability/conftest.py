"""Tiny worlds for the reliability tests: one per stage, built once per session from the root conftest's
tokenizer, tiny Llama and data files, plus the argv of each stage's tiny CLI run."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.reliability import harness

TINY_PIPELINE = harness.REPO / "tests" / "configs" / "pipeline_tiny.yaml"
CONTROL_SMOKE = harness.REPO / "configs" / "control" / "smoke.yaml"


def write_jsonl(path: Path, rows: list) -> Path:
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return path


@pytest.fixture(scope="session")
def pairs_files(tmp_path_factory) -> dict[str, Path]:
    from tests.rlhf.test_dpo import _pairs

    d = tmp_path_factory.mktemp("rel_pairs")
    return {"train": write_jsonl(d / "train.jsonl", _pairs(16, seed=1)),
            "test": write_jsonl(d / "test.jsonl", _pairs(6, seed=2))}


@pytest.fixture(scope="session")
def ppo_world(tmp_path_factory, tokenizer, tiny_model_dir, sft_files) -> dict[str, Path]:
    from tests.rlhf.test_ppo import build_ppo_world

    return build_ppo_world(tmp_path_factory.mktemp("rel_ppo_world"), tokenizer, tiny_model_dir, sft_files)


@pytest.fixture(scope="session")
def stage_argv(tiny_model_dir, sft_files, pairs_files, ppo_world):
    """``stage -> argv`` (without ``--output_dir``) of a tiny run that checkpoints every step or two."""
    common = ["--threads", "1", "--tensorboard", "false"]
    return {
        "sft": ["sft", "--model", str(tiny_model_dir), "--train_data", str(sft_files["train"]),
                "--eval_data", str(sft_files["test"]), "--max_length", "48", "--batch_size", "8",
                "--max_steps", "6", "--save_every", "1", "--eval_every", "3", "--log_every", "1",
                "--lr", "3e-3", "--max_eval_examples", "8", *common],
        "reward": ["reward", "--model", str(tiny_model_dir), "--train_data", str(pairs_files["train"]),
                   "--eval_data", str(pairs_files["test"]), "--max_length", "64", "--batch_size", "4",
                   "--max_steps", "6", "--save_every", "1", "--eval_every", "3", "--log_every", "1",
                   "--lr", "3e-3", *common],
        "dpo": ["dpo", "--model", str(tiny_model_dir), "--train_data", str(pairs_files["train"]),
                "--eval_data", str(pairs_files["test"]), "--max_length", "64", "--batch_size", "4",
                "--max_steps", "6", "--save_every", "1", "--eval_every", "3", "--log_every", "1",
                "--lr", "5e-3", *common],
        "ppo": ["ppo", "--model", str(ppo_world["sft"]), "--reward_model", str(ppo_world["rm"]),
                "--train_prompts", str(ppo_world["train"]), "--test_prompts", str(ppo_world["test"]),
                "--algo", "ppo", "--batch_size", "4", "--minibatch_size", "4", "--ppo_epochs", "2",
                "--max_steps", "5", "--max_new_tokens", "6", "--save_every", "1", "--eval_every", "2",
                "--eval_batch_size", "8", "--lr", "1e-3", "--gold_judge", "rlhf.tasks.sentiment:gold_judge",
                *common],
        "control": ["control", "--config", str(CONTROL_SMOKE), "--total_env_steps", "1280",
                    "--checkpoint_every", "256", "--eval_every", "512", "--keep_checkpoints", "2",
                    "--plot", "false", "--progress", "false", "--threads", "1"],
        "pipeline": ["pipeline", "--config", str(TINY_PIPELINE), "--threads", "1", "--eval_intermediate", "false"],
    }
