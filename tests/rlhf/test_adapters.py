"""LoRA through peft: the adapter-disabled reference is the base, adapter dirs reload exactly, `rlhf merge`."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from cli.main import main
from rlhf.adapters import (PeftConfig, adapter_base, adapter_disabled, is_adapter_dir, load_causal_lm_any,
                           load_reward_model_any, parameter_report, save_adapter, wrap)
from rlhf.models import load_causal_lm, load_reward_model, load_tokenizer
from tests.rlhf.tiny_models import build_model, build_tokenizers


@pytest.fixture(scope="module")
def base_dir(tmp_path_factory) -> Path:
    """A tiny GPT-2 whose tokenizer has no pad token (loading adds one and resizes the embeddings)."""
    root = tmp_path_factory.mktemp("adapters")
    return build_model("gpt2", build_tokenizers(root)["plain"], root / "gpt2").path


def _randomise_lora(model: torch.nn.Module, seed: int = 0) -> None:
    """LoRA's B starts at zero (the adapter is a no-op); give it values so the adapter changes the model."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if "lora_B" in name:
                p.copy_(torch.randn(p.shape, generator=g) * 0.5)


def _batch(tokenizer):
    enc = tokenizer(["the movie was great", "a film"], add_special_tokens=False, padding=True, return_tensors="pt")
    return enc["input_ids"], enc["attention_mask"]


def _adapter(base_dir: Path, out: Path, seed: int = 0):
    tok = load_tokenizer(str(base_dir))
    model = wrap(load_causal_lm(str(base_dir), tok), PeftConfig(enabled=True, r=4, alpha=8))
    _randomise_lora(model, seed)
    save_adapter(model, tok, out)
    return model, tok


def test_only_the_adapter_trains_and_the_disabled_adapter_is_the_base(base_dir):
    tok = load_tokenizer(str(base_dir))
    torch.manual_seed(0)
    base = load_causal_lm(str(base_dir), tok)
    ids, mask = _batch(tok)
    base_logits = base(input_ids=ids, attention_mask=mask).logits.detach().clone()
    model = wrap(base, PeftConfig(enabled=True, r=4, alpha=8))
    trainable = [n for n, p in model.named_parameters() if p.requires_grad]
    assert trainable and all("lora_" in n for n in trainable)
    assert "trainable of" in parameter_report(model) and "MiB" in parameter_report(model)
    _randomise_lora(model)
    adapted = model(input_ids=ids, attention_mask=mask).logits
    with adapter_disabled(model):
        ref = model(input_ids=ids, attention_mask=mask).logits
    assert not torch.allclose(adapted, base_logits, atol=1e-3)
    torch.testing.assert_close(ref, base_logits, rtol=0, atol=0)  # the reference costs no second copy


def test_adapter_dir_reloads_exactly_and_merge_matches_to_1e5(base_dir, tmp_path):
    from transformers import AutoModelForCausalLM

    model, tok = _adapter(base_dir, tmp_path / "adapter")
    assert is_adapter_dir(tmp_path / "adapter") and Path(adapter_base(tmp_path / "adapter")) == base_dir.resolve()
    ids, mask = _batch(tok)
    model.eval()
    expect = model(input_ids=ids, attention_mask=mask).logits
    reloaded = load_causal_lm_any(str(tmp_path / "adapter"), load_tokenizer(str(tmp_path / "adapter"))).eval()
    torch.testing.assert_close(reloaded(input_ids=ids, attention_mask=mask).logits, expect, rtol=0, atol=1e-6)

    assert main(["merge", str(tmp_path / "adapter"), "--output_dir", str(tmp_path / "merged")]) == 0
    merged = AutoModelForCausalLM.from_pretrained(str(tmp_path / "merged")).eval()  # plain transformers, no peft
    assert not (tmp_path / "merged" / "adapter_config.json").exists()
    got = merged(input_ids=ids, attention_mask=mask).logits
    assert (got - expect).abs().max().item() <= 1e-5


def test_merge_refuses_what_it_cannot_do(base_dir, tmp_path, capsys):
    assert main(["merge", str(base_dir), "--output_dir", str(tmp_path / "m")]) == 2
    assert "not an adapter directory" in capsys.readouterr().err
    _adapter(base_dir, tmp_path / "adapter")
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "x").write_text("x")
    assert main(["merge", str(tmp_path / "adapter"), "--output_dir", str(tmp_path / "busy")]) == 2
    assert "already holds files" in capsys.readouterr().err


def test_reward_model_adapter_trains_its_head_and_merges(base_dir, tmp_path):
    from transformers import AutoModelForSequenceClassification

    from rlhf.reward_model import reward_scores

    tok = load_tokenizer(str(base_dir))
    torch.manual_seed(0)
    rm = wrap(load_reward_model(str(base_dir), tok), PeftConfig(enabled=True, r=4), task_type="SEQ_CLS")
    assert any("score" in n and p.requires_grad for n, p in rm.named_parameters())  # the new head trains in full
    _randomise_lora(rm)
    save_adapter(rm, tok, tmp_path / "rm_adapter")
    ids, mask = _batch(tok)
    rm.eval()
    expect = reward_scores(rm, ids, mask)
    again = load_reward_model_any(str(tmp_path / "rm_adapter"), load_tokenizer(str(tmp_path / "rm_adapter"))).eval()
    torch.testing.assert_close(reward_scores(again, ids, mask), expect, rtol=0, atol=1e-6)
    assert main(["merge", str(tmp_path / "rm_adapter"), "--output_dir", str(tmp_path / "rm_merged")]) == 0
    plain = AutoModelForSequenceClassification.from_pretrained(str(tmp_path / "rm_merged")).eval()
    assert (reward_scores(plain, ids, mask) - expect).abs().max().item() <= 1e-5
