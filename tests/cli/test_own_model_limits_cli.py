"""A user's own model and data through the CLI: sequences longer than the model's positions, task defaults that
stay with the task's data, bf16 autocast on CPU (issue 14).

The model is a tiny random-init Llama of :mod:`tests.rlhf.tiny_models` with only 32 positions, the data are
TRL-format rows whose prompt + response are longer than that.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from cli.main import main
from tests.rlhf.tiny_models import build_model, build_tokenizers, datasets_for, write_rows

POSITIONS = 32
STEPS = ["--max_steps", "2", "--batch_size", "4", "--threads", "1", "--tensorboard", "false"]


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("own_model")
    tok = build_tokenizers(root)["plain"]
    model = build_model("llama", tok, root / "llama32", max_position_embeddings=POSITIONS).path
    d = datasets_for(root / "data")
    rows = [json.loads(x) for x in d["prefs"].read_text().splitlines()]
    long = [{"prompt": " ".join([r["prompt"]] * 4), "chosen": r["chosen"] * 3, "rejected": r["rejected"] * 3}
            for r in rows]  # every prompt + response far beyond 32 tokens
    return {"model": model, "root": root,
            "sft": write_rows(root / "long" / "sft.jsonl", [{"prompt": r["prompt"], "completion": r["chosen"]}
                                                            for r in long]),
            "prefs": write_rows(root / "long" / "prefs.jsonl", long),
            "prompts": write_rows(root / "long" / "prompts.jsonl", [{"prompt": r["prompt"]} for r in long])}


def _warned_once(err: str) -> None:
    lines = [ln for ln in err.splitlines() if "is longer than the model's 32 positions" in ln]
    assert len(lines) == 1, err
    assert "cut to 32 tokens" in lines[0]
    # how many were cut, and to what length (the data set's note)
    assert re.search(r"[1-9]\d* (examples|pairs) truncated and \d+ dropped at max_length 32", err), err


@pytest.mark.parametrize("cmd", ["sft", "reward", "dpo", "kto"])
def test_training_data_longer_than_positions_is_cut_with_one_warning(world, tmp_path, capsys, cmd):
    data = world["sft"] if cmd == "sft" else world["prefs"]
    # max_length defaults to 128 > 32 positions; no --eval_data: a user's data gets no default held-out file
    argv = [cmd, "--model", str(world["model"]), "--output_dir", str(tmp_path / cmd), "--train_data", str(data),
            *STEPS]
    assert main(argv) == 0
    err = capsys.readouterr().err
    _warned_once(err)
    assert "note: eval_data: none" in err  # the sentiment task's held-out file is not read for a user's data
    summary = json.loads((tmp_path / cmd / "summary.json").read_text())
    assert summary["steps"] == 2


def test_ppo_prompt_plus_response_longer_than_positions(world, tmp_path, capsys):
    argv = ["ppo", "--model", str(world["model"]), "--reward_model", "rlhf.tasks.sentiment:gold_judge",
            "--output_dir", str(tmp_path / "ppo"), "--train_prompts", str(world["prompts"]), "--algo", "grpo",
            "--num_samples_per_prompt", "2", "--minibatch_size", "4", "--ppo_epochs", "1", "--max_new_tokens", "12",
            "--max_prompt_length", "64", *STEPS]
    assert main(argv) == 0
    err = capsys.readouterr().err
    assert "keep their last 20" in err and "test_prompts: none" in err, err
    # no room left for a prompt: one line, exit 2
    argv[argv.index("12")] = "32"
    assert main(argv[:-len(STEPS)] + ["--overwrite", *STEPS]) == 2
    assert "leaves no room for a prompt" in capsys.readouterr().err


def test_sft_default_eval_data_only_with_the_task_train_data():
    from rl_core.infra.config import paired_default
    from rlhf.commands.ppo import PPOConfig
    from rlhf.commands.sft import SFTConfig

    assert paired_default(SFTConfig(), "eval_data", "train_data") == SFTConfig().eval_data  # the task's own pair
    assert paired_default(SFTConfig(train_data="mine.jsonl"), "eval_data", "train_data") is None
    assert paired_default(SFTConfig(train_data="a", eval_data="b"), "eval_data", "train_data") == "b"
    assert paired_default(PPOConfig(train_prompts="mine.jsonl"), "test_prompts", "train_prompts") is None


@pytest.mark.parametrize("cmd", ["sft", "reward", "dpo", "ppo"])
def test_bf16_autocast_on_cpu(world, tmp_path, cmd):
    """--precision bf16 runs on CPU: a few steps, a finite loss, parameters changed (fp32 master weights)."""
    import torch
    from safetensors.torch import load_file

    out = tmp_path / cmd
    data = {"sft": world["sft"], "ppo": world["prompts"]}.get(cmd, world["prefs"])
    argv = [cmd, "--model", str(world["model"]), "--output_dir", str(out), "--precision", "bf16", "--lr", "1e-2",
            "--max_length", "32", *STEPS]
    # (ppo: a reward that varies between a prompt's samples, so the group advantages are not all 0; the task's
    # judge gives this untrained model's samples 0 each, and its parameters moved only by the mismatch of an fp32
    # rollout and a bf16 update, now both bf16)
    argv += (["--train_prompts", str(data), "--reward_model", "rlhf.rewards:response_chars", "--algo", "grpo",
              "--num_samples_per_prompt", "2", "--minibatch_size", "4", "--max_new_tokens", "6"]
             if cmd == "ppo" else ["--train_data", str(data)])
    if cmd == "ppo":
        argv.remove("--max_length"), argv.remove("32")
    assert main(argv) == 0
    rows = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    losses = [v for r in rows for k, v in r.items() if k.startswith("loss") or k == "train/loss"]
    assert losses and all(torch.isfinite(torch.tensor(float(v))) for v in losses), rows
    before, after = load_file(str(world["model"] / "model.safetensors")), load_file(str(out / "model.safetensors"))
    common = [k for k in after if k in before and after[k].shape == before[k].shape]
    assert common and any(not torch.equal(before[k], after[k]) for k in common)
    assert all(after[k].dtype == torch.float32 for k in common)  # autocast: the saved weights stay fp32


def test_ref_dtype_bf16_frozen_models(world, tmp_path):
    """--ref_dtype bf16: the DPO/PPO reference and PPO's reward model are loaded in bf16 (half the memory), their
    log-probs close to fp32's but not equal; dpo, ppo and evaluate run with it."""
    import torch

    from rlhf.commands.dpo import DPOConfig, load_models
    from rlhf.sequence import sequence_logprobs

    cfg = DPOConfig(model=str(world["model"]), ref_dtype="bf16")
    _, policy, reference = load_models(cfg, "cpu")
    assert {p.dtype for p in reference.parameters()} == {torch.bfloat16}
    assert {p.dtype for p in policy.parameters()} == {torch.float32}
    ids = torch.randint(5, 500, (2, 20))
    mask = torch.ones_like(ids)
    with torch.no_grad():
        lp32, lp16 = (sequence_logprobs(m, ids, mask, mask)[0] for m in (policy, reference))
    assert lp16.dtype == torch.float32 and 0 < (lp32 - lp16).abs().max() < 0.2  # upcast; less exact, close

    reward = tmp_path / "reward"
    assert main(["reward", "--model", str(world["model"]), "--output_dir", str(reward), "--train_data",
                 str(world["prefs"]), "--max_length", "32", *STEPS]) == 0
    assert main(["dpo", "--model", str(world["model"]), "--output_dir", str(tmp_path / "dpo"), "--train_data",
                 str(world["prefs"]), "--max_length", "32", "--ref_dtype", "bf16", "--precompute_ref", "false",
                 *STEPS]) == 0
    assert main(["ppo", "--model", str(world["model"]), "--reward_model", str(reward), "--output_dir",
                 str(tmp_path / "ppo"), "--train_prompts", str(world["prompts"]), "--ref_dtype", "bf16",
                 "--critic", "value_head", "--minibatch_size", "4", "--ppo_epochs", "1", "--max_new_tokens", "6",
                 *STEPS]) == 0
    rows = [json.loads(x) for x in (tmp_path / "ppo" / "metrics.jsonl").read_text().splitlines()]
    assert all(torch.isfinite(torch.tensor(r["objective/kl"])) for r in rows if "objective/kl" in r)
    assert main(["evaluate", "--models", str(world["model"]), "--prompts", str(world["prompts"]), "--max_prompts", "4",
                 "--max_new_tokens", "4", "--reward_model", str(reward), "--ref_dtype", "bf16", "--output_dir",
                 str(tmp_path / "eval")]) == 0
