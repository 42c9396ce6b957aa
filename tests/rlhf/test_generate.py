"""rlhf.commands.generate: seeded batched sampling equals plain transformers' generate; the command writes JSON lines."""

from __future__ import annotations

import json

import pytest
import torch

from rl_core.infra.config import UserError
from rlhf.commands.generate import GenerateConfig, generate_samples, run_generate, sample_completions

PROMPTS = ["the movie was", "i thought the acting was", "honestly , the plot", "i"]


@pytest.fixture(scope="module")
def loaded(tiny_model_dir):
    from rlhf.models import load_causal_lm, load_tokenizer

    tok = load_tokenizer(str(tiny_model_dir), padding_side="left")
    return load_causal_lm(str(tiny_model_dir), tok), tok


def test_same_seed_same_samples_and_batching_is_seeded_once(loaded):
    model, tok = loaded
    a = sample_completions(model, tok, PROMPTS, max_new_tokens=8, seed=1, batch_size=2)
    b = sample_completions(model, tok, PROMPTS, max_new_tokens=8, seed=1, batch_size=2)
    c = sample_completions(model, tok, PROMPTS, max_new_tokens=8, seed=2, batch_size=2)
    assert a == b and a != c and len(a) == 4 and all(isinstance(x, str) for x in a)


def test_saved_model_in_plain_transformers_generates_the_same_tokens(loaded, tiny_model_dir):
    from transformers import AutoModelForCausalLM, AutoTokenizer

    model, tok = loaded
    ours = generate_samples(model, tok, PROMPTS, max_new_tokens=10, temperature=0.9, top_k=20, top_p=0.95,
                            seed=7, batch_size=len(PROMPTS))
    plain = AutoModelForCausalLM.from_pretrained(tiny_model_dir).eval()
    ptok = AutoTokenizer.from_pretrained(tiny_model_dir, padding_side="left")
    enc = ptok(PROMPTS, add_special_tokens=False, padding=True, return_tensors="pt")
    torch.manual_seed(7)
    out = plain.generate(**enc, max_new_tokens=10, do_sample=True, temperature=0.9, top_k=20, top_p=0.95,
                         pad_token_id=ptok.pad_token_id, eos_token_id=ptok.eos_token_id)
    for sample, row in zip(ours, out[:, enc["input_ids"].shape[1]:].tolist()):
        assert row[: len(sample.completion_ids)] == sample.completion_ids
        assert sample.finished == (ptok.eos_token_id in row)


def test_greedy_is_deterministic_without_seed(loaded):
    model, tok = loaded
    a = generate_samples(model, tok, PROMPTS, max_new_tokens=6, temperature=0.0, seed=None)
    b = generate_samples(model, tok, PROMPTS[::-1], max_new_tokens=6, temperature=0.0, seed=None)
    # left padding + position ids from the mask: a row's greedy output does not depend on its batch mates
    assert [s.completion_ids for s in a] == [s.completion_ids for s in b[::-1]]


def test_run_generate_prompt_and_file(tmp_path, tiny_model_dir, capsys):
    run_generate(GenerateConfig(model=str(tiny_model_dir), prompt="the movie was", max_new_tokens=5))
    line = json.loads(capsys.readouterr().out.strip())
    assert line["prompt"] == "the movie was" and isinstance(line["completion"], str)
    prompts = tmp_path / "p.jsonl"
    prompts.write_text("".join(json.dumps({"prompt": p}) + "\n" for p in PROMPTS))
    out = tmp_path / "out.jsonl"
    run_generate(GenerateConfig(model=str(tiny_model_dir), prompts_file=str(prompts), output_file=str(out),
                                num_samples=2, max_new_tokens=5, batch_size=3))
    rows = [json.loads(x) for x in out.read_text().splitlines()]
    assert [r["prompt"] for r in rows] == [p for p in PROMPTS for _ in range(2)]


def test_run_generate_needs_exactly_one_prompt_source(tiny_model_dir):
    with pytest.raises(UserError, match="exactly one"):
        run_generate(GenerateConfig(model=str(tiny_model_dir)))
    with pytest.raises(UserError, match="exactly one"):
        run_generate(GenerateConfig(model=str(tiny_model_dir), prompt="a", prompts_file="b.jsonl"))
