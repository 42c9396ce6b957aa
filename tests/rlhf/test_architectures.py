"""Bring your own model: every command on tiny random-init models of real architectures, through the CLI.

Eight architectures (GPT-2, Llama, Qwen2, Qwen3, GPT-NeoX, Mistral, Phi, Gemma) with a locally trained
byte-level BPE tokenizer and a ChatML template in four variants (no pad, pad == EOS, a BOS on every encode,
EOS == end of turn; ``{% generation %}`` markers or none), see :mod:`tests.rlhf.tiny_models`. Each
architecture runs one chain -- sft -> reward -> dpo -> ppo/rloo/grpo, generate, score, evaluate -- for two
steps per stage, on conversational data for half of them and standard data for the other half (each tokenizer
variant sees both), from JSON Lines, Parquet and ``save_to_disk`` sources. Every model a stage saves must
load with plain transformers.

The chat-format tests at the end pin the two bugs of issue 14: an end of turn doubled by an appended EOS,
and an end of turn that never stops generation when it differs from the tokenizer's EOS.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from cli.main import main
from tests.rlhf.tiny_models import (ARCHS, END_OF_TEXT, IM_END, TOKENIZERS, build_all, build_end_of_turn_model,
                                    build_tokenizers, chat, datasets_for, write_rows)

STEPS = ["--max_steps", "2", "--batch_size", "4", "--threads", "1", "--tensorboard", "false"]


@dataclass(frozen=True)
class Chain:
    """The data one architecture's chain runs on."""

    sft: str
    prefs: str
    prompts: str
    algo: str

    @property
    def conversational(self) -> bool:
        return self.prompts == "prompts_chat"


# Each tokenizer variant meets conversational and standard data once (gpt2/gpt_neox share "plain", ...).
CHAINS = {
    "gpt2": Chain("sft_messages", "prefs_chat", "prompts_chat", "ppo"),
    "llama": Chain("sft_pc", "prefs", "prompts", "rloo"),
    "qwen2": Chain("sft_chat_pc", "prefs_chat_implicit", "prompts_chat", "grpo"),
    "qwen3": Chain("sft_text", "prefs_implicit", "prompts", "ppo"),
    "gpt_neox": Chain("sft_pc_parquet", "prefs_parquet", "prompts", "grpo"),
    "mistral": Chain("sft_messages_disk", "prefs_chat_disk", "prompts_chat", "rloo"),
    "phi": Chain("sft_chat_pc", "prefs_chat", "prompts_chat", "grpo"),
    "gemma": Chain("sft_pc", "prefs_implicit", "prompts", "ppo"),
}
assert set(CHAINS) == set(ARCHS)
COMMANDS = ["sft", "reward", "dpo", "ppo", "generate", "score", "evaluate"]
DEPENDS = {"reward": ["sft"], "dpo": ["sft"], "ppo": ["sft", "reward"], "generate": ["sft"], "score": ["reward"],
           "evaluate": ["sft", "dpo", "reward"]}


class World:
    """The built models and data, and each (arch, command) run, done once on first need."""

    def __init__(self, root: Path):
        self.root = root
        self.models = build_all(root / "models")
        self.data = datasets_for(root / "data")
        self.done: dict[tuple[str, str], int] = {}

    def out(self, arch: str, cmd: str) -> Path:
        return self.root / "runs" / arch / cmd

    def argv(self, arch: str, cmd: str) -> list[str]:
        c, d, out = CHAINS[arch], self.data, lambda s: str(self.out(arch, s))
        base = str(self.models[arch].path)
        if cmd == "sft":
            return ["sft", "--model", base, "--output_dir", out("sft"), "--train_data", str(d[c.sft]),
                    "--eval_data", "null", "--max_length", "48", *STEPS]
        if cmd in ("reward", "dpo"):
            return [cmd, "--model", out("sft"), "--output_dir", out(cmd), "--train_data", str(d[c.prefs]),
                    "--eval_data", "null", "--max_length", "48", *STEPS]
        if cmd == "ppo":
            k = "1" if c.algo == "ppo" else "2"
            return ["ppo", "--model", out("sft"), "--reward_model", out("reward"), "--output_dir", out("ppo"),
                    "--train_prompts", str(d[c.prompts]), "--test_prompts", "null", "--algo", c.algo,
                    "--num_samples_per_prompt", k, "--minibatch_size", "4", "--ppo_epochs", "1",
                    "--max_new_tokens", "6", *STEPS]
        if cmd == "generate":
            return ["generate", "--model", out("sft"), "--prompts_file", str(d[c.prompts]), "--max_new_tokens", "4",
                    "--max_prompts", "2", "--output_file", str(self.out(arch, "generate.jsonl"))]
        if cmd == "score":
            return ["score", "--reward_model", out("reward"), "--input", str(d["score"]),
                    "--output", str(self.out(arch, "score.jsonl"))]
        if cmd == "evaluate":
            return ["evaluate", "--output_dir", out("evaluate"), "--models", f"{out('sft')},{out('dpo')}",
                    "--prompts", str(d[c.prompts]), "--max_prompts", "4", "--reward_model", out("reward"),
                    "--gold_judge", "null", "--grammar", "null", "--max_new_tokens", "4"]
        raise KeyError(cmd)

    def run(self, arch: str, cmd: str) -> int:
        if (arch, cmd) not in self.done:
            for dep in DEPENDS.get(cmd, []):
                assert self.run(arch, dep) == 0, f"{arch}: {dep} (needed by {cmd}) failed"
            self.done[arch, cmd] = main(self.argv(arch, cmd))
        return self.done[arch, cmd]


@pytest.fixture(scope="session")
def world(tmp_path_factory) -> World:
    return World(tmp_path_factory.mktemp("architectures"))


def _loads_with_plain_transformers(path: Path, kind: str) -> None:
    from transformers import AutoModelForCausalLM, AutoModelForSequenceClassification, AutoTokenizer

    cls = AutoModelForSequenceClassification if kind == "reward" else AutoModelForCausalLM
    model = cls.from_pretrained(str(path))
    assert model.config.architectures and AutoTokenizer.from_pretrained(str(path)) is not None
    if kind == "reward":
        assert model.config.num_labels == 1


# generate and evaluate read conversational prompts as ppo does (the one prompt loader, rlhf.sampling.load_prompts)
@pytest.mark.parametrize("arch, cmd", [pytest.param(a, c, id=f"{a}-{c}") for a in ARCHS for c in COMMANDS])
def test_command_runs_on_architecture(world, arch, cmd):
    assert world.run(arch, cmd) == 0
    out = world.out(arch, cmd)
    if cmd in ("sft", "dpo", "ppo"):
        _loads_with_plain_transformers(out, "causal_lm")
        assert json.loads((out / "summary.json").read_text())["steps"] == 2
    elif cmd == "reward":
        _loads_with_plain_transformers(out, "reward")
    elif cmd == "generate":
        rows = [json.loads(x) for x in world.out(arch, "generate.jsonl").read_text().splitlines()]
        assert len(rows) == 2 and all("completion" in r for r in rows)
    elif cmd == "score":
        rows = [json.loads(x) for x in world.out(arch, "score.jsonl").read_text().splitlines()]
        assert len(rows) == 16 and all(isinstance(r["score"], float) for r in rows)
    elif cmd == "evaluate":
        assert (out / "eval.json").is_file()


# ----------------------------------------------------------------------------- the two chat bugs of issue 14
@pytest.fixture(scope="module")
def toks(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("chat_tokenizers")
    build_tokenizers(root)
    return {name: root / "tokenizers" / name for name in TOKENIZERS}


def _conversation_files(root: Path) -> dict[str, Path]:
    conv = chat("the movie was", "great fun .")
    return {
        "messages": write_rows(root / "messages.jsonl", [{"messages": conv}]),
        "chat_pc": write_rows(root / "chat_pc.jsonl", [{"prompt": conv[:1], "completion": conv[1:]}]),
        "prefs_chat": write_rows(root / "prefs_chat.jsonl", [
            {"prompt": conv[:1], "chosen": conv[1:], "rejected": [{"role": "assistant", "content": "dull ."}]}]),
        "prefs_chat_implicit": write_rows(root / "prefs_implicit.jsonl", [
            {"chosen": conv, "rejected": [conv[0], {"role": "assistant", "content": "dull ."}]}]),
    }



@pytest.mark.parametrize("variant", ["plain", "eos_is_eot"])
def test_one_end_of_turn_per_conversational_example(toks, tmp_path, variant):
    """Every conversational example -- SFT as messages or as prompt/completion, both sides of a preference
    pair, explicit or implicit prompt -- is one user turn and one assistant turn, each closed by ONE end of
    turn, and ends at the assistant's end of turn (where the sampler stops), with no EOS appended after it."""
    from rlhf.pairs import build_preference_dataset
    from rlhf.data import build_lm_dataset
    from rlhf.models import load_tokenizer

    tok = load_tokenizer(str(toks[variant]))
    eot, eos = tok.convert_tokens_to_ids(IM_END), tok.eos_token_id
    files = _conversation_files(tmp_path)
    sequences = {fmt: build_lm_dataset(files[fmt], tok, max_length=64)[0][0]["input_ids"]
                 for fmt in ("messages", "chat_pc")}
    for fmt in ("prefs_chat", "prefs_chat_implicit"):
        ex = build_preference_dataset(files[fmt], tok, max_length=64, verbose=False)[0][0]
        sequences[f"{fmt}/chosen"] = ex["prompt_ids"] + ex["chosen_ids"]
        sequences[f"{fmt}/rejected"] = ex["prompt_ids"] + ex["rejected_ids"]
    for name, ids in sequences.items():
        assert ids.count(eot) == 2, (name, tok.decode(ids))
        if eos != eot:
            assert eos not in ids, (name, tok.decode(ids))
    for name, ids in sequences.items():
        assert ids[-1] == eot, (name, tok.decode(ids))  # not the template's trailing newline either
    assert sequences["messages"] == sequences["chat_pc"] == sequences["prefs_chat/chosen"]



def test_end_of_turn_stops_generation_when_it_is_not_eos(toks, tmp_path):
    """A GPT-2/Pythia-like tokenizer with a ChatML template: EOS is <|endoftext|>, the end of turn
    <|im_end|>. (a) After chat SFT the saved generation config stops on both. (b) A model that emits
    <|im_end|> at once stops there, in ppo's sampler and in evaluate's (one token, counted as ended)."""
    from rlhf.models import load_tokenizer

    tok = load_tokenizer(str(toks["plain"]))
    eot, eos = tok.convert_tokens_to_ids(IM_END), tok.convert_tokens_to_ids(END_OF_TEXT)
    data = datasets_for(tmp_path / "data", n=8)
    # (a) the generation config of a chat-SFT model
    from tests.rlhf.tiny_models import build_model

    base = build_model("gpt2", load_tokenizer_raw(toks["plain"]), tmp_path / "base").path
    assert main(["sft", "--model", str(base), "--output_dir", str(tmp_path / "sft"), "--train_data",
                 str(data["sft_messages"]), "--eval_data", "null", "--max_length", "48", *STEPS]) == 0
    gen = json.loads((tmp_path / "sft" / "generation_config.json").read_text())
    stop = gen["eos_token_id"] if isinstance(gen["eos_token_id"], list) else [gen["eos_token_id"]]
    assert eot in stop and eos in stop

    # (b) the samplers stop on the end of turn
    model = build_end_of_turn_model(load_tokenizer_raw(toks["plain"]), tmp_path / "eot_model")
    assert main(["ppo", "--model", str(model), "--reward_model", "rlhf.tasks.sentiment:gold_judge",
                 "--output_dir", str(tmp_path / "ppo"), "--train_prompts", str(data["prompts"]), "--test_prompts",
                 "null", "--algo", "rloo", "--num_samples_per_prompt", "2", "--minibatch_size", "4",
                 "--ppo_epochs", "1", "--max_new_tokens", "8", "--log_every", "1", "--max_steps", "1",
                 "--batch_size", "2", "--threads", "1", "--tensorboard", "false"]) == 0
    rows = [json.loads(x) for x in (tmp_path / "ppo" / "metrics.jsonl").read_text().splitlines()]
    assert rows[-1]["val/num_eos_tokens"] == 4
    assert main(["evaluate", "--output_dir", str(tmp_path / "eval"), "--models", str(model), "--prompts",
                 str(data["prompts"]), "--max_prompts", "4", "--gold_judge", "null", "--grammar", "null",
                 "--max_new_tokens", "8"]) == 0
    result = json.loads((tmp_path / "eval" / "eval.json").read_text())
    metrics = _first_model_metrics(result)
    assert metrics["eos_rate"] == 1.0 and metrics["mean_length"] == 1.0


def load_tokenizer_raw(path: Path) -> Any:
    """The tokenizer exactly as saved (no pad added): what a model directory is built with."""
    from transformers import AutoTokenizer

    return AutoTokenizer.from_pretrained(str(path))


def _first_model_metrics(result: dict[str, Any]) -> dict[str, Any]:
    models = result["models"]
    entry = models[0] if isinstance(models, list) else next(iter(models.values()))
    return entry.get("metrics", entry)
