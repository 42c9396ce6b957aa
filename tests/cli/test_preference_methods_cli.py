"""`rlhf kto`, `rlhf online_dpo` and `rlhf dpo --loss_type orpo|simpo` end to end through the CLI, in-process, on
a tiny model: a run, its summary and model directories, and one-line config errors."""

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

    root = tmp_path_factory.mktemp("prefs_cli")
    tok = build_tokenizer()
    save_model(build_tiny_lm(tok, hidden_size=32, num_layers=2, num_heads=2, intermediate_size=64, seed=0), tok,
               root / "model")
    pairs = _pairs(16, seed=1)
    _write_jsonl(root / "train.jsonl", pairs)
    _write_jsonl(root / "test.jsonl", _pairs(6, seed=2))
    _write_jsonl(root / "prompts.jsonl", [{"prompt": p["prompt"]} for p in pairs])
    common = "batch_size: 4\nmax_steps: 2\nlog_every: 1\nsave_every: 2\nlr: 0.005\ntensorboard: false\n"
    (root / "kto.yaml").write_text(f"model: {root / 'model'}\ntrain_data: {root / 'train.jsonl'}\n"
                                   f"eval_data: {root / 'test.jsonl'}\nmax_length: 64\n" + common)
    (root / "dpo.yaml").write_text(f"model: {root / 'model'}\ntrain_data: {root / 'train.jsonl'}\n"
                                   f"eval_data: {root / 'test.jsonl'}\nmax_length: 64\n" + common)
    (root / "online.yaml").write_text(f"model: {root / 'model'}\ntrain_prompts: {root / 'prompts.jsonl'}\n"
                                      "reward_model: rlhf.tasks.sentiment:gold_judge\nmax_new_tokens: 8\n" + common)
    return root


def _summary(out):
    return json.loads((out / "summary.json").read_text())


def test_kto_cli(tiny, tmp_path):
    out = tmp_path / "kto"
    assert main(["kto", "--config", str(tiny / "kto.yaml"), "--output_dir", str(out), "--desirable_weight", "1.2",
                 "--threads", "1"]) == 0
    s = _summary(out)
    assert s["stage"] == "kto" and s["steps"] == 2 and s["data"]["train"]["format"] == "pairs"
    assert (out / "models" / "step-0000002" / "config.json").is_file()
    assert all(math.isfinite(r["train/loss"]) for r in read_metrics(out) if "train/loss" in r)


@pytest.mark.parametrize("loss_type", ["orpo", "simpo"])
def test_dpo_reference_free_cli(tiny, tmp_path, loss_type):
    out = tmp_path / loss_type
    assert main(["dpo", "--config", str(tiny / "dpo.yaml"), "--output_dir", str(out), "--loss_type", loss_type,
                 "--threads", "1"]) == 0
    s = _summary(out)
    assert s["loss_type"] == loss_type and s["reference_model_loaded"] is False


def test_online_dpo_cli(tiny, tmp_path):
    out = tmp_path / "online"
    assert main(["online_dpo", "--config", str(tiny / "online.yaml"), "--output_dir", str(out), "--threads", "1"]) == 0
    s = _summary(out)
    assert s["stage"] == "online_dpo" and s["steps"] == 2 and set(s["models"]) == {"0", "2"}


@pytest.mark.parametrize("cmd,extra,message", [
    ("kto", ["--loss_type", "bco"], "loss_type"),
    ("kto", ["--batch_size", "1"], "batch_size must be >= 2"),
    ("dpo", ["--loss_type", "orpo", "--label_smoothing", "0.1"], "label_smoothing"),
    ("online_dpo", ["--beta", "0"], "beta must be > 0"),
])
def test_config_errors_are_one_line(tiny, tmp_path, capsys, cmd, extra, message):
    cfg = {"kto": "kto.yaml", "dpo": "dpo.yaml", "online_dpo": "online.yaml"}[cmd]
    assert main([cmd, "--config", str(tiny / cfg), "--output_dir", str(tmp_path / "x"), *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("error:") and message in err[-1]
