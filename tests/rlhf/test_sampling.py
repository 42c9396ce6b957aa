"""rlhf.sampling: one sampling config section for every command that samples, one prompt loader, one sampler."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from rl_core.infra.config import ConfigError
from rlhf.commands.evaluate import EvaluateConfig
from rlhf.commands.generate import GenerateConfig
from rlhf.commands.ppo import PPOConfig
from rlhf.commands.preferences import PreferencesConfig
from rlhf.sampling import SAMPLING_HELP, SamplingConfig, load_prompts, render_prompt, sample_batch

SAMPLING_COMMANDS = [PPOConfig, EvaluateConfig, GenerateConfig, PreferencesConfig]


@pytest.mark.parametrize("cls", SAMPLING_COMMANDS)
def test_every_sampling_command_has_the_one_section(cls):
    assert issubclass(cls, SamplingConfig)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for name, text in SAMPLING_HELP.items():
        assert fields[name].metadata["help"] == text, (cls.__name__, name)


def test_commands_keep_their_own_defaults():
    assert [cls().max_new_tokens for cls in SAMPLING_COMMANDS] == [24, 32, 32, 48]
    assert {(cls().temperature, cls().top_k, cls().top_p) for cls in SAMPLING_COMMANDS} == {(1.0, 0, 1.0)}


@pytest.mark.parametrize("cls", SAMPLING_COMMANDS)
@pytest.mark.parametrize("bad, message", [({"top_p": 0.0}, "top_p must be in (0, 1]"),
                                          ({"top_k": -1}, "top_k must be >= 0"),
                                          ({"max_new_tokens": 0}, "max_new_tokens must be > 0")])
def test_the_section_validates_once_for_all(cls, bad, message):
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace("]", r"\]")):
        cls(**bad)


def test_ppo_alone_needs_a_positive_temperature():
    GenerateConfig(temperature=0.0)  # greedy decoding
    EvaluateConfig(temperature=0.0)
    with pytest.raises(ConfigError, match="temperature must be > 0"):
        PPOConfig(temperature=0.0)


def test_one_prompt_loader_renders_chat_prompts(tmp_path, tokenizer):
    chat = [{"role": "user", "content": "the movie was"}]
    f = tmp_path / "p.jsonl"
    f.write_text(json.dumps({"prompt": "i thought"}) + "\n" + json.dumps({"prompt": chat}) + "\n")
    prompts = load_prompts(str(f), tokenizer)
    assert prompts[0] == "i thought" and prompts[1] == render_prompt(chat, tokenizer) != "the movie was"
    assert load_prompts(str(f), tokenizer, max_prompts=1) == ["i thought"]
    with pytest.raises(Exception, match="give a prompt file"):
        load_prompts("", tokenizer, what="prompts")


def test_temperature_zero_is_greedy(tiny_model_dir):
    from rlhf.models import load_causal_lm, load_tokenizer
    from rlhf.sequence import forward_logits

    tok = load_tokenizer(str(tiny_model_dir), padding_side="left")
    model = load_causal_lm(str(tiny_model_dir), tok).eval()
    rollout = sample_batch(model, tok, ["the movie was"], max_new_tokens=4, temperature=0.0)
    ids = rollout.input_ids
    P = rollout.prompt_length
    with torch.no_grad():
        logits = forward_logits(model, ids, rollout.attention_mask)
    steps = int(rollout.lengths[0])
    assert torch.equal(ids[0, P:P + steps], logits[0, P - 1:P - 1 + steps].argmax(-1))
