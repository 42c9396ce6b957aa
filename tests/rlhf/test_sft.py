"""SFT and pretraining on a tiny model: a few steps learn, save, reload identically, and resume exactly."""

from __future__ import annotations

import json
import shutil

import pytest
import torch

from rl_core.infra.config import ConfigError
from rl_core.infra.runs import read_metrics
from rlhf.commands.sft import PretrainConfig, SFTConfig, train_pretrain, train_sft

from ..conftest import TINY_LM


def _sft_cfg(tmp_path, model_dir, files, **kw):
    base = dict(output_dir=str(tmp_path / "sft"), model=str(model_dir), train_data=str(files["train"]),
                eval_data=str(files["test"]), batch_size=8, max_steps=6, lr=3e-3, log_every=2, save_every=3,
                max_length=48, tensorboard=False, lr_scheduler="constant")
    return SFTConfig(**{**base, **kw})


def _state(model_dir):
    from transformers import AutoModelForCausalLM

    return AutoModelForCausalLM.from_pretrained(model_dir).state_dict()


def test_sft_smoke(tmp_path, tiny_model_dir, sft_files):
    cfg = _sft_cfg(tmp_path, tiny_model_dir, sft_files)
    summary = train_sft(cfg)
    out = tmp_path / "sft"
    # finite losses, held-out completion loss before and after, a checkpoint, summary.json
    rows = read_metrics(out)
    losses = [r["train/loss"] for r in rows if "train/loss" in r]
    assert len(losses) == 3 and all(torch.isfinite(torch.tensor(losses)))
    assert summary["eval_loss"] < summary["initial_eval_loss"]
    assert (out / "checkpoints" / "step-0000006" / "trainer_state.json").is_file()
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk["steps"] == 6 and on_disk["data"]["train"]["examples"] == 64
    # parameters changed, and the saved directory reloads to exactly the trained weights
    before, after = _state(tiny_model_dir), _state(out)
    assert any(not torch.equal(before[k], after[k]) for k in before)
    from accelerate.utils import load_checkpoint_in_model  # noqa: F401  (accelerate reads the same files)
    from safetensors.torch import load_file

    ckpt = load_file(str(out / "checkpoints" / "step-0000006" / "model.safetensors"))
    for k, v in ckpt.items():
        assert torch.equal(v, after[k]), k


def test_sft_resume_equals_uninterrupted(tmp_path, tiny_model_dir, sft_files):
    full_cfg = _sft_cfg(tmp_path / "full", tiny_model_dir, sft_files, lr_scheduler="cosine", warmup_ratio=0.2)
    train_sft(full_cfg)
    # Simulate a run killed after step 4: keep the step-3 checkpoint, drop everything written later,
    # and leave a metrics line the killed run wrote after its checkpoint.
    cut = tmp_path / "cut" / "sft"
    shutil.copytree(tmp_path / "full" / "sft", cut)
    shutil.rmtree(cut / "checkpoints" / "step-0000006")
    for name in ("summary.json", "model.safetensors", "config.json"):
        (cut / name).unlink()
    with open(cut / "metrics.jsonl", "a") as f:
        f.write(json.dumps({"step": 4, "train/loss": 123.0}) + "\n")
    cut_cfg = _sft_cfg(tmp_path / "cut", tiny_model_dir, sft_files, lr_scheduler="cosine", warmup_ratio=0.2)
    summary = train_sft(cut_cfg, resume=True)
    assert summary["resumed_from"].endswith("step-0000003")
    a, b = _state(tmp_path / "full" / "sft"), _state(cut)
    assert all(torch.equal(a[k], b[k]) for k in a)

    def losses(d):
        return [(r["step"], r.get("train/loss"), r.get("eval/loss")) for r in read_metrics(d)]

    assert losses(tmp_path / "full" / "sft") == losses(cut)


def test_pretrain_smoke_reports_perplexity(tmp_path, tokenizer_dir, sft_files):
    cfg = PretrainConfig(output_dir=str(tmp_path / "base"), tokenizer=str(tokenizer_dir),
                         train_data=str(sft_files["corpus"]), eval_data=str(sft_files["corpus"]), batch_size=16,
                         max_steps=4, lr=3e-3, log_every=2, max_length=48, tensorboard=False, **TINY_LM)
    summary = train_pretrain(cfg)
    assert summary["eval_perplexity"] < summary["initial_eval_perplexity"]
    rows = read_metrics(tmp_path / "base")
    assert [r["step"] for r in rows if "eval/perplexity" in r] == [0, 4]
    assert summary["data"]["train"]["format"] == "text"
    from transformers import AutoModelForCausalLM

    assert AutoModelForCausalLM.from_pretrained(tmp_path / "base").config.num_hidden_layers == 2


def test_sft_on_chat_data(tmp_path, tiny_model_dir):
    from ..conftest import write_jsonl

    rows = [{"messages": [{"role": "user", "content": "the movie was"},
                          {"role": "assistant", "content": "great ."}]}] * 8
    path = write_jsonl(tmp_path / "chat.jsonl", rows)
    cfg = SFTConfig(output_dir=str(tmp_path / "chat"), model=str(tiny_model_dir), train_data=str(path),
                    eval_data=str(path), batch_size=4, max_steps=2, max_length=32, tensorboard=False)
    summary = train_sft(cfg)
    assert summary["data"]["train"]["format"] == "messages" and summary["data"]["train"]["loss_tokens"] == 8 * 3


def test_config_checks():
    with pytest.raises(ConfigError, match="max_position_embeddings"):
        PretrainConfig(max_length=256, max_position_embeddings=128)
    with pytest.raises(ConfigError, match="divisible"):
        PretrainConfig(hidden_size=30, num_heads=4)
