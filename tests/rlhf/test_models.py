"""rlhf.models: local/hub resolution, pad != EOS, tiny-model sizes, plain-HF saving."""

from __future__ import annotations

import time

import pytest
import torch

from rl_core.infra.config import UserError
from rlhf.models import (build_tiny_lm, count_parameters, load_causal_lm, load_tokenizer, resolve_model_source,
                         save_model)


def _word_tokenizer(words, **special):
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    vocab = {w: i for i, w in enumerate(words)}
    backend = Tokenizer(models.WordLevel(vocab=vocab, unk_token="<unk>"))
    backend.pre_tokenizer = pre_tokenizers.WhitespaceSplit()
    return PreTrainedTokenizerFast(tokenizer_object=backend, unk_token="<unk>", **special)


def test_load_local_model_dir(tiny_model_dir, tokenizer):
    tok = load_tokenizer(str(tiny_model_dir), padding_side="left")
    assert tok.padding_side == "left"
    assert load_tokenizer(str(tiny_model_dir)).padding_side == "right"
    model = load_causal_lm(str(tiny_model_dir), tok)
    assert model.config.pad_token_id == tok.pad_token_id == 0
    assert model.config.eos_token_id == tok.eos_token_id == 1
    assert model.get_input_embeddings().weight.shape[0] == len(tok)


@pytest.mark.parametrize("name", ["/no/such/model", "./missing-model", "runs/none/here"])
def test_missing_local_path_is_a_user_error(name):
    with pytest.raises(UserError, match="no such directory"):
        resolve_model_source(name)


def test_unknown_hub_id_fails_fast_offline():
    t = time.perf_counter()
    with pytest.raises(UserError, match="not in the hub cache"):
        load_causal_lm("no-such-owner/no-such-model-xyz")
    assert time.perf_counter() - t < 5


def test_directory_without_config_is_a_user_error(tmp_path):
    with pytest.raises(UserError, match="config.json"):
        load_causal_lm(str(tmp_path))


@pytest.mark.parametrize("case", ["missing", "equal_to_eos"])
def test_pad_token_added_and_embeddings_resized(tmp_path, tiny_model_dir, case):
    words = ["<unk>", "<eos>", "the", "movie", "was", "great", "."]
    special = {"eos_token": "<eos>"} if case == "missing" else {"eos_token": "<eos>", "pad_token": "<eos>"}
    _word_tokenizer(words, **special).save_pretrained(tmp_path)
    tok = load_tokenizer(str(tmp_path))
    assert tok.pad_token == "<pad>" and tok.pad_token_id == len(words) != tok.eos_token_id
    # The caller resizes: a model with fewer rows than the tokenizer grows to len(tokenizer).
    small = build_tiny_lm(_word_tokenizer(words, eos_token="<eos>", pad_token="<unk>"), hidden_size=16,
                          num_layers=1, num_heads=2, intermediate_size=32)
    save_model(small, _word_tokenizer(words, eos_token="<eos>", pad_token="<unk>"), tmp_path / "m")
    model = load_causal_lm(str(tmp_path / "m"), tok)
    assert model.get_input_embeddings().weight.shape[0] == len(tok) == len(words) + 1
    assert model.config.pad_token_id == tok.pad_token_id


@pytest.mark.parametrize("arch", ["llama", "gpt2"])
def test_tiny_lm_default_size_is_about_1_to_5m(tokenizer, arch):
    model = build_tiny_lm(tokenizer, arch)
    # llama: 1.1M at the defaults; GPT-2's MLP has two matrices instead of three (0.87M)
    assert 800_000 <= count_parameters(model) <= 5_000_000
    ids = torch.tensor([[5, 6, 7]])
    assert model(input_ids=ids).logits.shape == (1, 3, len(tokenizer))


def test_build_is_seeded(tokenizer):
    a = build_tiny_lm(tokenizer, hidden_size=16, num_layers=1, num_heads=2, intermediate_size=32, seed=3)
    b = build_tiny_lm(tokenizer, hidden_size=16, num_layers=1, num_heads=2, intermediate_size=32, seed=3)
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))


def test_saved_dir_is_plain_hf(tmp_path, tokenizer):
    from transformers import AutoModelForCausalLM, AutoTokenizer, GenerationConfig

    model = build_tiny_lm(tokenizer, "gpt2", hidden_size=16, num_layers=1, num_heads=2, intermediate_size=32, seed=0)
    save_model(model, tokenizer, tmp_path)
    assert (tmp_path / "model.safetensors").is_file() and (tmp_path / "config.json").is_file()
    gen = GenerationConfig.from_pretrained(tmp_path)
    assert (gen.pad_token_id, gen.eos_token_id, gen.bos_token_id) == (0, 1, 2)
    plain = AutoModelForCausalLM.from_pretrained(tmp_path)
    tok = AutoTokenizer.from_pretrained(tmp_path)
    assert tok.pad_token_id == 0 and tok.eos_token_id == 1 and tok.chat_template
    ids = torch.tensor([[5, 9, 11, 2]])
    model.eval()
    assert torch.equal(plain(input_ids=ids).logits, model(input_ids=ids).logits)


def test_local_saving_and_loading_print_no_transformers_bars(tmp_path, tokenizer, capsys):
    """A pipeline saves and loads a dozen local models: transformers' per-model "Writing model shards" and
    "Loading weights" bars are silenced there (and only there: its global setting is left as it was)."""
    from transformers import AutoModelForCausalLM
    from transformers.utils import logging as hf_logging

    hf_logging.enable_progress_bar()
    model = build_tiny_lm(tokenizer, hidden_size=16, num_layers=1, num_heads=2, intermediate_size=32, seed=0)
    model.save_pretrained(tmp_path / "plain")  # the control: transformers' own call does print its bar
    AutoModelForCausalLM.from_pretrained(tmp_path / "plain")
    shown = capsys.readouterr().err
    assert "Writing model shards" in shown and "Loading weights" in shown
    save_model(model, tokenizer, tmp_path / "ours")
    load_causal_lm(str(tmp_path / "ours"), tokenizer)
    shown = capsys.readouterr()
    assert "Writing model shards" not in shown.err + shown.out and "Loading weights" not in shown.err + shown.out
    assert hf_logging.is_progress_bar_enabled()
