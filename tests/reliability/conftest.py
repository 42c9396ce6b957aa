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


# Checkpoint directories (relative to the run dir) watched during a reference run, and child patches per stage.
STAGE_WATCH = {s: ["checkpoints"] for s in ("sft", "reward", "dpo", "ppo", "control")}
STAGE_WATCH["pipeline"] = [f"{s}/checkpoints" for s in ("base", "sft", "reward", "ppo", "dpo")]
NO_REPORT = (("rlhf.commands.report", "write_report", "tests.reliability.harness:stub_report"),)
STAGE_PATCHES = {"pipeline": NO_REPORT}


class Reference:
    """An uninterrupted run of a stage: its directory and when each (checkpoint dir, step) first appeared."""

    def __init__(self, run: Path, first: dict[tuple[str, int], float]):
        self.run, self.first = run, first

    def gap_after(self, d: str, step: int, default: float = 0.3) -> float:
        """Seconds from checkpoint ``step`` of ``d`` to the next one (``default`` when unknown)."""
        later = sorted(t for (dd, s), t in self.first.items() if dd == d and s > step)
        return later[0] - self.first[(d, step)] if later and (d, step) in self.first else default


@pytest.fixture(scope="session")
def references(stage_argv, tmp_path_factory):
    """``references(stage) -> Reference``: each stage's uninterrupted run, run once per session."""
    cache: dict[str, Reference] = {}

    def get(stage: str) -> Reference:
        if stage not in cache:
            root = tmp_path_factory.mktemp(f"ref_{stage}")
            run, dirs = root / "run", STAGE_WATCH[stage]
            out, seen = harness.run_cli([*stage_argv[stage], "--output_dir", str(run)], cwd=root,
                                        log=root / "ref.log", patches=STAGE_PATCHES.get(stage, ()),
                                        watch=lambda: tuple(harness.latest_step(run / d) for d in dirs))
            assert out.exitcode == 0, out.log[-3000:]
            first: dict[tuple[str, int], float] = {}
            for t, steps in seen:
                for d, s in zip(dirs, steps):
                    first.setdefault((d, s), t)
            cache[stage] = Reference(run, first)
        return cache[stage]

    return get


def compare_runs(ref: Path, other: Path, finals: list[str], metrics: list[str]) -> dict:
    """Largest differences between two runs' final tensors and metrics rows (and whether they are equal)."""
    out: dict = {"weights": {}, "metrics": {}}
    for rel in finals:
        a, b = harness.tensors(ref / rel), harness.tensors(other / rel)
        out["weights"][rel] = {"max_abs_diff": harness.max_abs_diff(a, b), "bitwise": harness.bitwise_equal(a, b)}
    for rel in metrics:
        ra, rb = harness.metric_rows(ref / rel), harness.metric_rows(other / rel)
        out["metrics"][rel] = {"rows": len(ra), "max_abs_diff": harness.metrics_diff(ra, rb), "equal": ra == rb}
    return out


def assert_same_run(result: dict) -> None:
    bad_w = {k: v for k, v in result["weights"].items() if not v["bitwise"]}
    bad_m = {k: v for k, v in result["metrics"].items() if not v["equal"]}
    assert not bad_w and not bad_m, f"weights {bad_w}, metrics {bad_m}"
