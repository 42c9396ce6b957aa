"""LoRA on every training stage through the CLI: adapters in PEFT's format, adapter dirs accepted downstream,
the reference = the adapter disabled, gradient checkpointing, and kill + --resume bit-identical."""

from __future__ import annotations

import json
import signal
from pathlib import Path

import pytest

from cli.main import main
from tests.rlhf.tiny_models import build_all, datasets_for

LORA = ["--peft.enabled", "true", "--peft.r", "4", "--peft.alpha", "8"]
STEPS = ["--batch_size", "4", "--threads", "1", "--tensorboard", "false"]


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("lora")
    models = build_all(root / "models", ["llama", "gpt2"])
    return {"root": root, "llama": models["llama"].path, "gpt2": models["gpt2"].path,
            "data": datasets_for(root / "data")}


def _adapter_loads_with_peft(path: Path, kind: str = "causal_lm") -> None:
    from peft import AutoPeftModelForCausalLM, AutoPeftModelForSequenceClassification

    assert (path / "adapter_config.json").is_file() and (path / "adapter_model.safetensors").is_file()
    assert not (path / "model.safetensors").exists()  # an adapter, not a second copy of the weights
    cls = AutoPeftModelForSequenceClassification if kind == "reward" else AutoPeftModelForCausalLM
    cls.from_pretrained(str(path))


def _sft(world, out: Path, *extra: str) -> list[str]:
    return ["sft", "--model", str(world["llama"]), "--output_dir", str(out), "--train_data",
            str(world["data"]["sft_messages"]), "--eval_data", "null", "--max_length", "48", *STEPS, *LORA, *extra]


def test_lora_chain_sft_reward_dpo_ppo_evaluate_merge(world, tmp_path, capsys):
    d = world["data"]
    sft = tmp_path / "sft"
    assert main(_sft(world, sft, "--max_steps", "2", "--gradient_checkpointing", "true")) == 0
    err = capsys.readouterr().err
    assert "trainable of" in err and "MiB" in err  # the parameter and memory report at start
    _adapter_loads_with_peft(sft)
    # a later stage's --model takes the adapter directory
    assert main(["reward", "--model", str(sft), "--output_dir", str(tmp_path / "rm"), "--train_data",
                 str(d["prefs_chat"]), "--eval_data", "null", "--max_length", "48", "--max_steps", "2",
                 "--gradient_checkpointing", "true", *STEPS, *LORA]) == 0
    _adapter_loads_with_peft(tmp_path / "rm", "reward")
    assert main(["dpo", "--model", str(sft), "--output_dir", str(tmp_path / "dpo"), "--train_data",
                 str(d["prefs_chat"]), "--eval_data", "null", "--max_length", "48", "--max_steps", "2",
                 "--precompute_ref", "false", "--gradient_checkpointing", "true", *STEPS, *LORA]) == 0
    _adapter_loads_with_peft(tmp_path / "dpo")
    rows = [json.loads(x) for x in (tmp_path / "dpo" / "metrics.jsonl").read_text().splitlines()]
    first = next(r for r in rows if "train/loss" in r)
    assert first["train/loss"] == pytest.approx(0.6931, abs=2e-3)  # policy == reference (adapter off) at start
    assert main(["ppo", "--model", str(sft), "--reward_model", str(tmp_path / "rm"), "--output_dir",
                 str(tmp_path / "ppo"), "--train_prompts", str(d["prompts_chat"]), "--test_prompts", "null",
                 "--algo", "ppo", "--minibatch_size", "4", "--ppo_epochs", "1", "--max_new_tokens", "6",
                 "--max_steps", "2", *STEPS, *LORA]) == 0
    _adapter_loads_with_peft(tmp_path / "ppo")
    _adapter_loads_with_peft(tmp_path / "ppo" / "critic", "reward")  # the critic: its own adapter
    # downstream commands read adapter directories
    assert main(["generate", "--model", str(tmp_path / "ppo"), "--prompt", "the movie was", "--max_new_tokens",
                 "4"]) == 0
    assert main(["score", "--reward_model", str(tmp_path / "rm"), "--prompt", "the movie was", "--response",
                 "great ."]) == 0
    assert main(["evaluate", "--output_dir", str(tmp_path / "eval"), "--models", str(sft), str(tmp_path / "dpo"),
                 "--prompts", str(d["prompts"]), "--max_prompts", "4", "--reward_model", str(tmp_path / "rm"),
                 "--max_new_tokens", "4"]) == 0
    assert main(["merge", str(tmp_path / "dpo"), "--output_dir", str(tmp_path / "merged")]) == 0
    from transformers import AutoModelForCausalLM

    AutoModelForCausalLM.from_pretrained(str(tmp_path / "merged"))


def test_kill_and_resume_with_lora_is_bit_identical(world, tmp_path):
    from tests.reliability import harness

    argv = _sft(world, tmp_path / "ref", "--max_steps", "6", "--save_every", "1", "--keep_checkpoints", "10",
                "--lr", "0.01")
    assert main(argv) == 0
    cut = tmp_path / "cut"
    cut_argv = [a if a != str(tmp_path / "ref") else str(cut) for a in argv]
    harness.start_warm()
    o = harness.run_until(cut_argv, cwd=tmp_path, log=tmp_path / "cut.log",
                          when=harness.checkpoint_reached(cut / "checkpoints", 3), delay=0.0)
    assert o.exitcode in (0, -signal.SIGKILL), o.log[-3000:]
    assert o.killed, "the run ended before the kill landed"
    final = harness.run_cli([*cut_argv, "--resume"], cwd=tmp_path, log=tmp_path / "final.log")[0]
    assert final.exitcode == 0, final.log[-3000:]
    a, b = harness.tensors(tmp_path / "ref"), harness.tensors(cut)
    assert a and harness.bitwise_equal(a, b), harness.max_abs_diff(a, b)
    assert harness.metric_rows(tmp_path / "ref") == harness.metric_rows(cut)


def _metrics_without_timings(out: Path) -> list[dict]:
    """A run's metrics rows less what the clock decides (times, rates)."""
    return [{k: v for k, v in json.loads(x).items() if not k.startswith("time/") and "per_s" not in k
             and "per_second" not in k} for x in (out / "metrics.jsonl").read_text().splitlines()]


def test_bf16_base_weights_give_the_same_run_as_fp32_ones(world, tmp_path):
    """``--precision bf16`` keeps a LoRA model's frozen adapted weights in bf16 (``peft.base_dtype auto``): every
    use of them is an autocast matmul, which casts an fp32 weight to the same bf16 values, so each stage's
    metrics are bit-identical to ``--peft.base_dtype fp32``'s (the lean path for Llama, peft's layers and HF's
    forward for GPT-2), and the weights report shows the bf16 base."""
    d = world["data"]
    bf16 = ["--precision", "bf16", "--max_steps", "3", "--eval_data", "null", "--max_length", "48"]
    gold = tmp_path / "gold.jsonl"  # fresh samples with gold scores: the reward stage's gold Pearson pass
    gold.write_text("".join(json.dumps({"prompt": f"the movie was {i}", "response": " good" * (i % 4 + 1),
                                        "score": float(i % 4)}) + "\n" for i in range(8)))
    runs = {
        "sft": lambda m: ["sft", "--model", m, "--train_data", str(d["sft_messages"])],
        "reward": lambda m: ["reward", "--model", m, "--train_data", str(d["prefs_chat"]), "--gold_eval_data",
                             str(gold)],
        "dpo": lambda m: ["dpo", "--model", m, "--train_data", str(d["prefs_chat"])],
    }
    cases = [("llama", stage) for stage in runs] + [("gpt2", "sft")]
    for arch, stage in cases:
        rows = {}
        for base in ("fp32", "auto"):
            out = tmp_path / f"{arch}_{stage}_{base}"
            assert main([*runs[stage](str(world[arch])), "--output_dir", str(out), *STEPS, *LORA, *bf16,
                         "--peft.base_dtype", base]) == 0
            rows[base] = _metrics_without_timings(out)
        assert rows["auto"] == rows["fp32"] and any("train/loss" in r for r in rows["auto"]), (arch, stage)
        if stage == "reward":
            assert any("eval/gold_pearson" in r for r in rows["auto"])
    # ppo: rollout, reference, critic and update, with its critic's own adapter on the reward model
    rows = {}
    for base in ("fp32", "auto"):
        out = tmp_path / f"ppo_{base}"
        assert main(["ppo", "--model", str(world["llama"]), "--reward_model", str(tmp_path / "llama_reward_auto"),
                     "--output_dir", str(out), "--train_prompts", str(d["prompts_chat"]), "--test_prompts", "null",
                     "--algo", "ppo", "--minibatch_size", "4", "--ppo_epochs", "1", "--max_new_tokens", "6",
                     "--max_steps", "2", "--precision", "bf16", "--peft.base_dtype", base, *STEPS, *LORA]) == 0
        rows[base] = _metrics_without_timings(out)
    assert rows["auto"] == rows["fp32"]


def test_base_dtype_resolves_and_casts_only_the_adapted_base_weights(world):
    import torch

    from rlhf.adapters import PeftConfig, base_dtype, prepare_for_training, store_base_weights
    from rlhf.models import load_causal_lm, load_tokenizer

    on = PeftConfig(enabled=True, r=4, alpha=8)
    assert base_dtype(on, "bf16", sharded=False) is torch.bfloat16
    assert base_dtype(on, "fp32", sharded=False) is None
    assert base_dtype(on, "bf16", sharded=True) is None  # FSDP / ZeRO-3 shard one dtype per module
    assert base_dtype(PeftConfig(enabled=True, base_dtype="fp32"), "bf16", sharded=False) is None
    assert base_dtype(PeftConfig(enabled=True, base_dtype="bf16"), "fp32", sharded=False) is torch.bfloat16
    assert base_dtype(PeftConfig(enabled=False), "bf16", sharded=False) is None
    tok = load_tokenizer(str(world["llama"]))
    model = prepare_for_training(load_causal_lm(str(world["llama"]), tok), on, base_dtype=torch.bfloat16)
    for name, p in model.named_parameters():
        half = p.dtype == torch.bfloat16
        assert half == (name.endswith("base_layer.weight")), name  # embeddings, norms, adapters: fp32
        assert not (half and p.requires_grad)
    assert store_base_weights(model, torch.bfloat16) == 0  # already stored
