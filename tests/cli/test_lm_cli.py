"""The LM commands end to end through `rlhf` (cli.main.main): task -> pretrain -> sft -> generate."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from cli.main import main

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
SMALL_TASK = ["--n_corpus", "300", "--n_sft_train", "64", "--n_sft_test", "16", "--n_rl_train", "8", "--n_rl_test", "8"]


def _files(d: Path) -> dict[str, bytes]:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file() and p.name != "config.yaml"}


@pytest.fixture(scope="module")
def task_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("cli") / "task"
    assert main(["task", "sentiment", "--output_dir", str(d), *SMALL_TASK]) == 0
    return d


def test_task_is_reproducible_from_its_seed(tmp_path, task_dir):
    assert main(["task", "sentiment", "--output_dir", str(tmp_path / "again"), *SMALL_TASK]) == 0
    first, again = _files(task_dir), _files(tmp_path / "again")
    assert first == again and "sft_train.jsonl" in first and "tokenizer/tokenizer.json" in first
    assert main(["task", "sentiment", "--output_dir", str(tmp_path / "other"), "--seed", "1", *SMALL_TASK]) == 0
    assert _files(tmp_path / "other")["sft_train.jsonl"] != first["sft_train.jsonl"]


@pytest.fixture(scope="module")
def base_dir(task_dir) -> Path:
    d = task_dir.parent / "base"
    argv = ["pretrain", "--config", str(CONFIGS / "pretrain_tiny.yaml"), "--output_dir", str(d),
            "--tokenizer", str(task_dir / "tokenizer"), "--train_data", str(task_dir / "corpus_train.jsonl"),
            "--eval_data", str(task_dir / "corpus_test.jsonl"), "--threads", "1"]
    assert main(argv) == 0
    return d


def _sft_argv(task_dir, base_dir, out, *extra):
    return ["sft", "--config", str(CONFIGS / "sft_tiny.yaml"), "--model", str(base_dir), "--output_dir", str(out),
            "--train_data", str(task_dir / "sft_train.jsonl"), "--eval_data", str(task_dir / "sft_test.jsonl"),
            "--threads", "1", *extra]


def test_pretrain_sft_generate_end_to_end(tmp_path, task_dir, base_dir, capsys):
    base_summary = json.loads((base_dir / "summary.json").read_text())
    assert base_summary["stage"] == "pretrain" and base_summary["eval_perplexity"] > 1
    out = tmp_path / "sft"
    assert main(_sft_argv(task_dir, base_dir, out)) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["steps"] == 4 and (out / "config.yaml").is_file() and (out / "model.safetensors").is_file()
    # an existing run is refused without --resume/--overwrite; --resume of a finished run is a no-op that succeeds
    capsys.readouterr()
    assert main(_sft_argv(task_dir, base_dir, out)) == 2
    assert "already holds a run" in capsys.readouterr().err
    assert main(_sft_argv(task_dir, base_dir, out, "--resume")) == 0
    assert json.loads((out / "summary.json").read_text())["resumed_from"].endswith("step-0000004")
    capsys.readouterr()
    assert main(["generate", "--model", str(out), "--prompt", "the movie was", "--max_new_tokens", "6"]) == 0
    row = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert row["prompt"] == "the movie was"


def test_data_errors_are_one_line(tmp_path, task_dir, base_dir, capsys):
    assert main(_sft_argv(task_dir, base_dir, tmp_path / "a", "--train_data", str(tmp_path / "missing.jsonl"))) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("error: ") and "missing.jsonl: no such data file" in err
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"prompt": "the movie was", "completion": "great ."}\n{"prompt": "the movie was"}\n')
    assert main(_sft_argv(task_dir, base_dir, tmp_path / "b", "--train_data", str(bad))) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "bad.jsonl line 2: field 'completion' is missing" in err
    assert main(_sft_argv(task_dir, base_dir, tmp_path / "c", "--model", str(tmp_path / "nope" / "model"))) == 2
    assert "no such directory" in capsys.readouterr().err
