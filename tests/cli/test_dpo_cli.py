"""`rlhf dpo` end to end through the CLI, in-process: a tiny run, refusal to clobber, --resume, config errors."""

from __future__ import annotations

import json
import math

import pytest

from cli.main import main
from rl_core.infra.runs import read_metrics
from tests.rlhf.test_dpo import _pairs, _write_jsonl


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from rlhf.models import build_tiny_lm, save_model
    from rlhf.tasks.sentiment import build_tokenizer

    root = tmp_path_factory.mktemp("dpo_cli")
    tok = build_tokenizer()
    save_model(build_tiny_lm(tok, hidden_size=32, num_layers=2, num_heads=2, intermediate_size=64, seed=0), tok,
               root / "model")
    _write_jsonl(root / "train.jsonl", _pairs(16, seed=1))
    _write_jsonl(root / "test.jsonl", _pairs(6, seed=2))
    (root / "dpo.yaml").write_text(
        f"model: {root / 'model'}\ntrain_data: {root / 'train.jsonl'}\neval_data: {root / 'test.jsonl'}\n"
        "batch_size: 4\nmax_steps: 3\nlog_every: 1\nsave_every: 2\neval_every: 2\nlr: 0.005\n"
        "tensorboard: false\nmax_length: 64\n")
    return root


def test_dpo_cli_run_refuse_resume(tiny, tmp_path, capsys):
    out = tmp_path / "run"
    args = ["dpo", "--config", str(tiny / "dpo.yaml"), "--output_dir", str(out), "--beta", "0.2",
            "--loss_type", "cdpo", "--label_smoothing", "0.1", "--threads", "1"]
    assert main(args) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["stage"] == "dpo" and summary["steps"] == 3 and summary["loss_type"] == "cdpo"
    assert summary["beta"] == 0.2 and set(summary["models"]) == {"0", "2", "3"}
    assert (out / "config.yaml").is_file() and (out / "model.safetensors").is_file()
    assert (out / "models" / "step-0000002" / "config.json").is_file()
    rows = read_metrics(out)
    assert rows[0]["step"] == 0 and rows[0]["eval/loss"] == pytest.approx(math.log(2), abs=1e-5)
    assert all(math.isfinite(r["train/loss"]) for r in rows if "train/loss" in r)

    # a second run into the same directory is refused (one line, exit 2); --resume finishes it as is
    capsys.readouterr()
    assert main(args) == 2
    assert "already holds a run" in capsys.readouterr().err
    assert main([*args, "--resume"]) == 0
    assert json.loads((out / "summary.json").read_text())["resumed_from"].endswith("step-0000003")


@pytest.mark.parametrize("extra,message", [
    (["--loss_type", "robust"], "loss_type"),
    (["--label_smoothing", "0.1"], "label_smoothing applies to loss_type 'cdpo' only"),
    (["--beta", "0"], "beta must be > 0"),
    (["--bta", "0.1"], "did you mean '--beta'"),
    (["--train_data", "/nonexistent/prefs.jsonl"], "prefs.jsonl"),
    (["--model", "/nonexistent/model"], "no such directory"),
])
def test_dpo_cli_user_errors(tiny, tmp_path, capsys, extra, message):
    code = main(["dpo", "--config", str(tiny / "dpo.yaml"), "--output_dir", str(tmp_path / "bad"), *extra])
    err = capsys.readouterr().err
    assert code == 2, err
    assert message in err
    assert err.strip().splitlines()[-1].startswith("error: ")
