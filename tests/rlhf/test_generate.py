"""rlhf.commands.generate: the project's one sampler (rlhf.sampling), seeded once per run; the command writes JSON
lines and reads chat prompts as PPO and evaluation do."""

from __future__ import annotations

import json

import pytest

from rl_core.infra.config import UserError
from rlhf.commands.generate import GenerateConfig, run_generate
from rlhf.sampling import sample_responses

PROMPTS = ["the movie was", "i thought the acting was", "honestly , the plot", "i"]


@pytest.fixture(scope="module")
def loaded(tiny_model_dir):
    from rlhf.models import load_causal_lm, load_tokenizer

    tok = load_tokenizer(str(tiny_model_dir), padding_side="left")
    return load_causal_lm(str(tiny_model_dir), tok), tok


def test_same_seed_same_samples_and_batching_is_seeded_once(loaded):
    model, tok = loaded
    a = sample_responses(model, tok, PROMPTS, max_new_tokens=8, seed=1, batch_size=2).responses
    b = sample_responses(model, tok, PROMPTS, max_new_tokens=8, seed=1, batch_size=2).responses
    c = sample_responses(model, tok, PROMPTS, max_new_tokens=8, seed=2, batch_size=2).responses
    assert a == b and a != c and len(a) == 4 and all(isinstance(x, str) for x in a)


def test_greedy_is_deterministic_and_independent_of_batch_mates(loaded):
    model, tok = loaded
    a = sample_responses(model, tok, PROMPTS, max_new_tokens=6, temperature=0.0, seed=0)
    b = sample_responses(model, tok, PROMPTS[::-1], max_new_tokens=6, temperature=0.0, seed=1)
    # left padding + position ids from the mask: a row's greedy output does not depend on its batch mates
    assert a.responses == b.responses[::-1]


def test_the_command_writes_what_the_one_sampler_draws(loaded, tmp_path, tiny_model_dir):
    model, tok = loaded
    prompts = tmp_path / "p.jsonl"
    prompts.write_text("".join(json.dumps({"prompt": p}) + "\n" for p in PROMPTS))
    out = tmp_path / "out.jsonl"
    run_generate(GenerateConfig(model=str(tiny_model_dir), prompts_file=str(prompts), output_file=str(out),
                                max_new_tokens=7, temperature=0.9, top_k=20, top_p=0.95, seed=5, batch_size=3))
    rows = [json.loads(x) for x in out.read_text().splitlines()]
    want = sample_responses(model, tok, PROMPTS, max_new_tokens=7, temperature=0.9, top_k=20, top_p=0.95, seed=5,
                            batch_size=3)
    assert [r["completion"] for r in rows] == want.responses


def test_chat_prompts_are_rendered_with_the_chat_template(tmp_path, tiny_model_dir, tokenizer):
    from rlhf.sampling import render_prompt

    chat = [{"role": "user", "content": "the movie was"}]
    prompts = tmp_path / "chat.jsonl"
    prompts.write_text(json.dumps({"prompt": chat}) + "\n")
    out = tmp_path / "out.jsonl"
    run_generate(GenerateConfig(model=str(tiny_model_dir), prompts_file=str(prompts), output_file=str(out),
                                max_new_tokens=4))
    (row,) = [json.loads(x) for x in out.read_text().splitlines()]
    assert row["prompt"] == render_prompt(chat, tokenizer) != "the movie was"
    assert "the movie was" in row["prompt"]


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
    assert rows[0]["completion"] != rows[1]["completion"] or rows[2]["completion"] != rows[3]["completion"]


def test_run_generate_needs_exactly_one_prompt_source(tiny_model_dir):
    with pytest.raises(UserError, match="exactly one"):
        run_generate(GenerateConfig(model=str(tiny_model_dir)))
    with pytest.raises(UserError, match="exactly one"):
        run_generate(GenerateConfig(model=str(tiny_model_dir), prompt="a", prompts_file="b.jsonl"))
