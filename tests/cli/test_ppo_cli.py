"""`rlhf ppo` end to end through the CLI on a tiny world, its one-line errors, and the shipped configs."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest
import yaml

from cli.main import main
from tests.rlhf.test_ppo import build_ppo_world, tiny_ppo_kwargs

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def world(tmp_path_factory, tokenizer, tiny_model_dir, sft_files):
    return build_ppo_world(tmp_path_factory.mktemp("ppo_cli_world"), tokenizer, tiny_model_dir, sft_files)


def test_cli_ppo_runs_and_writes_a_plain_hf_model(world, tmp_path):
    out = tmp_path / "run"
    cfg = tiny_ppo_kwargs(world, "rloo", out, save_every=0, eval_every=0)
    cfg_file = tmp_path / "ppo.yaml"
    cfg_file.write_text(yaml.safe_dump({k: v for k, v in cfg.items() if k != "output_dir"}))
    assert main(["ppo", "--config", str(cfg_file), "--output_dir", str(out), "--max_steps", "2", "--threads", "1"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["algo"] == "rloo" and summary["steps"] == 2
    assert [p["step"] for p in summary["eval_curve"]] == [0, 2]
    assert yaml.safe_load((out / "config.yaml").read_text())["algo"] == "rloo"
    from transformers import AutoModelForCausalLM

    AutoModelForCausalLM.from_pretrained(str(out))  # a plain Hugging Face directory
    # The same command again refuses to clobber the run; --resume continues it (nothing left to do).
    argv = ["ppo", "--config", str(cfg_file), "--output_dir", str(out), "--max_steps", "2", "--threads", "1"]
    assert main(argv) == 2
    assert main([*argv, "--resume"]) == 0


@pytest.mark.parametrize("flags, message", [
    (["--algo", "grpo", "--num_samples_per_prompt", "1"], "num_samples_per_prompt must be >= 2"),
    (["--algo", "reinforce"], "set ppo_epochs: 1"),
    (["--algo", "ppo", "--reward_model", "rlhf.tasks.sentiment:gold_judge"], "set critic_model"),
    (["--algo", "ppo", "--critic", "value_head", "--reward_model", "no/such/dir/rm"], "reward_model"),
    (["--kl_estimator", "k9"], "kl_estimator"),
])
def test_cli_errors_are_one_line(world, tmp_path, capsys, flags, message):
    base = ["ppo", "--output_dir", str(tmp_path / "r"), "--model", str(world["sft"]), "--train_prompts",
            str(world["train"]), "--test_prompts", "null", "--max_steps", "1", "--batch_size", "2"]
    if "--reward_model" not in flags:
        base += ["--reward_model", str(world["rm"])]
    assert main([*base, *flags]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("error: ") and message in err, err


def test_cli_function_reward_with_value_head_critic(world, tmp_path):
    out = tmp_path / "fn"
    argv = ["ppo", "--output_dir", str(out), "--model", str(world["sft"]), "--train_prompts", str(world["train"]),
            "--test_prompts", "null", "--reward_model", "rlhf.tasks.sentiment:gold_judge", "--critic", "value_head",
            "--max_steps", "1", "--batch_size", "4", "--minibatch_size", "4", "--ppo_epochs", "1",
            "--max_new_tokens", "5", "--threads", "1", "--tensorboard", "false"]
    assert main(argv) == 0
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert rows[-1]["step"] == 1 and "objective/scores" in rows[-1]


@pytest.mark.parametrize("name", ["ppo", "rloo", "grpo"])
def test_shipped_sentiment_configs_resolve(name):
    from cli.config import resolve_config
    from rlhf.commands.ppo import PPOConfig

    cfg = resolve_config(PPOConfig, str(REPO / "configs" / "sentiment" / f"{name}.yaml"), argparse.Namespace())
    assert cfg.algo == name and cfg.gold_judge == "rlhf.tasks.sentiment:gold_judge"
    assert cfg.output_dir == f"runs/sentiment/{name}"
