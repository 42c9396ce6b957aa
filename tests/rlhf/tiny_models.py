"""Tiny random-init models of real architectures with a real (byte-level BPE, chat-templated) tokenizer.

A helper for the architecture tests, not a test module. What a user brings -- a GPT-2, Llama, Qwen, Pythia,
Mistral, Phi or Gemma checkpoint with a byte-level BPE tokenizer and a chat template -- is imitated here at
toy size (hidden 32, 2 layers, 64 positions), built from the transformers config classes and saved as plain
Hugging Face directories, so the commands see exactly what they would see with a downloaded model.

The tokenizer is trained locally with ``tokenizers`` (byte-level BPE) on text of the sentiment task and given
a ChatML-style template. Its variants are the ways real tokenizers differ and the commands must cope with:

- ``eos`` is ``<|endoftext|>`` (GPT-2 / Pythia / Qwen2.5-base given a ChatML template: the end of turn
  ``<|im_end|>`` is NOT the EOS) or ``<|im_end|>`` itself (Qwen2.5-instruct-like);
- a pad token or none (GPT-2, Llama, Pythia have none); a pad token equal to EOS (Qwen-base-like);
- a BOS that the tokenizer's post-processor adds on every encode (Llama-like) and the template writes, or none;
- ``{% generation %}`` markers around assistant turns (transformers' assistant-mask support) or none.

Usage::

    built = build_all(tmp_dir)            # {arch: ModelDir}; each a model + tokenizer directory
    built["gpt2"].path, built["gpt2"].tokenizer_spec.end_of_turn
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

END_OF_TEXT, IM_START, IM_END, BOS, PAD = "<|endoftext|>", "<|im_start|>", "<|im_end|>", "<s>", "<pad>"
SPECIAL_TOKENS = [END_OF_TEXT, IM_START, IM_END, BOS, PAD]
VOCAB_SIZE = 600
HIDDEN, LAYERS, HEADS, INTERMEDIATE, POSITIONS = 32, 2, 2, 64, 64


def chatml_template(*, bos: bool, generation_markers: bool) -> str:
    """A ChatML template (``<|im_start|>role\\ncontent<|im_end|>\\n``), optionally opened by the BOS token and
    with ``{% generation %}`` around the assistant content and its end of turn (as transformers documents)."""
    open_gen, close_gen = ("{% generation %}", "{% endgeneration %}") if generation_markers else ("", "")
    return (
        ("{{ bos_token }}" if bos else "")
        + "{% for message in messages %}"
        "{{ '<|im_start|>' + message['role'] + '\\n' }}"
        "{% if message['role'] == 'assistant' %}"
        f"{open_gen}{{{{ message['content'] + '<|im_end|>' }}}}{close_gen}{{{{ '\\n' }}}}"
        "{% else %}{{ message['content'] + '<|im_end|>' + '\\n' }}{% endif %}"
        "{% endfor %}"
        "{% if add_generation_prompt %}{{ '<|im_start|>assistant\\n' }}{% endif %}"
    )


@dataclass(frozen=True)
class TokenizerSpec:
    """One tokenizer variant: which special tokens play which role."""

    name: str
    eos: str = END_OF_TEXT
    pad: str | None = None  # None: no pad token (the commands must add one)
    bos: bool = False  # a BOS added by the post-processor on every encode and written by the template
    generation_markers: bool = False

    @property
    def end_of_turn(self) -> str:
        return IM_END


TOKENIZERS = {
    # GPT-2 / Pythia given a ChatML template: no pad, no BOS, end of turn != EOS
    "plain": TokenizerSpec("plain"),
    # Llama-like: a BOS on every encode, no pad, generation markers
    "bos_markers": TokenizerSpec("bos_markers", bos=True, generation_markers=True),
    # Qwen2.5-instruct-like: EOS is the end of turn; a pad token of its own
    "eos_is_eot": TokenizerSpec("eos_is_eot", eos=IM_END, pad=END_OF_TEXT, generation_markers=True),
    # Qwen2.5-base-like: pad == EOS == <|endoftext|> (the commands must add a distinct pad)
    "pad_is_eos": TokenizerSpec("pad_is_eos", pad=END_OF_TEXT),
}


@dataclass(frozen=True)
class ArchSpec:
    """A transformers config class, its tiny keyword arguments, and the tokenizer variant it is paired with."""

    name: str
    config_class: str
    kwargs: dict[str, Any]
    tokenizer: str


ARCHS = {
    "gpt2": ArchSpec("gpt2", "GPT2Config", dict(n_embd=HIDDEN, n_layer=LAYERS, n_head=HEADS, n_inner=INTERMEDIATE,
                                                n_positions=POSITIONS, resid_pdrop=0.0, embd_pdrop=0.0,
                                                attn_pdrop=0.0), "plain"),
    "llama": ArchSpec("llama", "LlamaConfig", dict(num_key_value_heads=1, tie_word_embeddings=False), "bos_markers"),
    "qwen2": ArchSpec("qwen2", "Qwen2Config", dict(num_key_value_heads=1, tie_word_embeddings=True), "eos_is_eot"),
    "qwen3": ArchSpec("qwen3", "Qwen3Config", dict(num_key_value_heads=1, head_dim=16, tie_word_embeddings=True),
                      "pad_is_eos"),
    "gpt_neox": ArchSpec("gpt_neox", "GPTNeoXConfig", dict(rotary_pct=0.25, use_parallel_residual=True,
                                                          hidden_dropout=0.0, attention_dropout=0.0), "plain"),
    "mistral": ArchSpec("mistral", "MistralConfig", dict(num_key_value_heads=1, sliding_window=32), "bos_markers"),
    "phi": ArchSpec("phi", "PhiConfig", dict(partial_rotary_factor=0.5, resid_pdrop=0.0, embd_pdrop=0.0,
                                             attention_dropout=0.0), "pad_is_eos"),
    "gemma": ArchSpec("gemma", "GemmaConfig", dict(num_key_value_heads=1, head_dim=16), "eos_is_eot"),
}


def _standard_sizes(spec: ArchSpec) -> dict[str, Any]:
    if spec.config_class == "GPT2Config":
        return {}
    return dict(hidden_size=HIDDEN, num_hidden_layers=LAYERS, num_attention_heads=HEADS,
                intermediate_size=INTERMEDIATE, max_position_embeddings=POSITIONS)


def corpus(n: int = 300, seed: int = 0) -> list[str]:
    """Sentences of the sentiment task's grammar (what the BPE merges are learned from)."""
    import random

    from rlhf.tasks.sentiment import sample_corpus, sample_review

    rng = random.Random(seed)
    return sample_corpus(n, seed) + [" ".join(sample_review(rng)) for _ in range(n)]


def build_bpe(texts: list[str]) -> Any:
    """A byte-level BPE ``tokenizers.Tokenizer`` trained on ``texts`` with the special tokens reserved."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers

    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=VOCAB_SIZE, special_tokens=SPECIAL_TOKENS, show_progress=False,
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet())
    tok.train_from_iterator(texts, trainer)
    return tok


def save_tokenizer(bpe: Any, spec: TokenizerSpec, out: Path) -> Any:
    """Wrap ``bpe`` as a ``PreTrainedTokenizerFast`` of variant ``spec`` and save it to ``out``."""
    import copy

    from tokenizers import processors
    from transformers import PreTrainedTokenizerFast

    bpe = copy.deepcopy(bpe)
    if spec.bos:
        bos_id = bpe.token_to_id(BOS)
        bpe.post_processor = processors.TemplateProcessing(single=f"{BOS} $A", pair=f"{BOS} $A {BOS} $B",
                                                           special_tokens=[(BOS, bos_id)])
    kw: dict[str, Any] = dict(eos_token=spec.eos, additional_special_tokens=[IM_START, IM_END])
    if spec.pad is not None:
        kw["pad_token"] = spec.pad
    if spec.bos:
        kw["bos_token"] = BOS
    tok = PreTrainedTokenizerFast(tokenizer_object=bpe, **kw)
    tok.chat_template = chatml_template(bos=spec.bos, generation_markers=spec.generation_markers)
    out.mkdir(parents=True, exist_ok=True)
    tok.save_pretrained(str(out))
    return tok


@dataclass(frozen=True)
class ModelDir:
    """A saved tiny model directory (weights, config, generation config, tokenizer)."""

    arch: str
    path: Path
    tokenizer_spec: TokenizerSpec
    num_parameters: int


def build_model(arch: str, tokenizer: Any, out: Path, *, seed: int = 0, **overrides: Any) -> ModelDir:
    """A random-init causal LM of ``arch`` sized to ``tokenizer``, saved with it to ``out``."""
    import torch
    import transformers
    from transformers import AutoModelForCausalLM, GenerationConfig

    spec = ARCHS[arch]
    ids = dict(eos_token_id=tokenizer.eos_token_id, pad_token_id=tokenizer.pad_token_id,
               bos_token_id=tokenizer.bos_token_id)
    cls = getattr(transformers, spec.config_class)
    config = cls(vocab_size=len(tokenizer), **(_standard_sizes(spec) | spec.kwargs | ids | overrides))
    torch.manual_seed(seed)
    model = AutoModelForCausalLM.from_config(config, dtype=torch.float32)
    model.generation_config = GenerationConfig(**{k: v for k, v in ids.items() if v is not None})
    out.mkdir(parents=True, exist_ok=True)
    model.save_pretrained(str(out))
    tokenizer.save_pretrained(str(out))
    n = sum(p.numel() for p in {id(p): p for p in model.parameters()}.values())
    return ModelDir(arch, out, TOKENIZERS[spec.tokenizer], n)


def build_tokenizers(root: Path) -> dict[str, Any]:
    """Every tokenizer variant, trained once, saved under ``root/tokenizers/<variant>``."""
    bpe = build_bpe(corpus())
    return {name: save_tokenizer(bpe, spec, root / "tokenizers" / name) for name, spec in TOKENIZERS.items()}


def build_all(root: Path, archs: list[str] | None = None) -> dict[str, ModelDir]:
    """Every architecture of :data:`ARCHS` (or ``archs``) saved under ``root/<arch>``."""
    toks = build_tokenizers(root)
    return {a: build_model(a, toks[ARCHS[a].tokenizer], root / a) for a in (archs or list(ARCHS))}


# ----------------------------------------------------------------------------- data in TRL's formats
def write_rows(path: Path, rows: list[dict[str, Any]]) -> Path:
    """Rows to ``path``: JSON Lines, Parquet (``.parquet``) or a ``save_to_disk`` directory (no suffix)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".jsonl":
        path.write_text("".join(json.dumps(r) + "\n" for r in rows))
        return path
    import datasets

    ds = datasets.Dataset.from_list(rows)
    if path.suffix == ".parquet":
        ds.to_parquet(str(path))
    else:
        ds.save_to_disk(str(path))
    return path


def chat(prompt: str, reply: str | None = None) -> list[dict[str, str]]:
    msgs = [{"role": "user", "content": prompt}]
    return msgs + ([{"role": "assistant", "content": reply}] if reply is not None else [])


def datasets_for(root: Path, n: int = 16, seed: int = 0) -> dict[str, Path]:
    """Small data sets in every TRL format the stages take, standard and conversational.

    Keys: ``sft_pc`` (prompt/completion), ``sft_text`` (language modelling), ``sft_messages``,
    ``sft_chat_pc`` (conversational prompt/completion), ``prefs`` (explicit prompt), ``prefs_implicit``
    (implicit prompt: chosen/rejected hold the whole text), ``prefs_chat`` (conversational explicit),
    ``prefs_chat_implicit``, ``prompts`` and ``prompts_chat`` (prompt-only), ``score`` (prompt/response).
    Parquet and save_to_disk copies are written for a few of them (``*_parquet``, ``*_disk``).
    """
    import random

    from rlhf.tasks.sentiment import sample_review

    rng = random.Random(seed)
    pairs = [sample_review(rng) for _ in range(n)]
    other = [sample_review(rng)[1] for _ in range(n)]
    out = {
        "sft_pc": [{"prompt": p, "completion": " " + c} for p, c in pairs],
        "sft_text": [{"text": f"{p} {c}"} for p, c in pairs],
        "sft_messages": [{"messages": chat(p, c)} for p, c in pairs],
        "sft_chat_pc": [{"prompt": chat(p), "completion": [{"role": "assistant", "content": c}]} for p, c in pairs],
        "prefs": [{"prompt": p, "chosen": " " + c, "rejected": " " + o} for (p, c), o in zip(pairs, other)],
        "prefs_implicit": [{"chosen": f"{p} {c}", "rejected": f"{p} {o}"} for (p, c), o in zip(pairs, other)],
        "prefs_chat": [{"prompt": chat(p), "chosen": [{"role": "assistant", "content": c}],
                        "rejected": [{"role": "assistant", "content": o}]} for (p, c), o in zip(pairs, other)],
        "prefs_chat_implicit": [{"chosen": chat(p, c), "rejected": chat(p, o)} for (p, c), o in zip(pairs, other)],
        "prompts": [{"prompt": p} for p, _ in pairs],
        "prompts_chat": [{"prompt": chat(p)} for p, _ in pairs],
        "score": [{"prompt": p, "response": " " + c} for p, c in pairs],
    }
    paths = {k: write_rows(root / f"{k}.jsonl", v) for k, v in out.items()}
    paths["sft_pc_parquet"] = write_rows(root / "sft_pc.parquet", out["sft_pc"])
    paths["prefs_parquet"] = write_rows(root / "prefs.parquet", out["prefs"])
    paths["sft_messages_disk"] = write_rows(root / "sft_messages_disk", out["sft_messages"])
    paths["prefs_chat_disk"] = write_rows(root / "prefs_chat_disk", out["prefs_chat"])
    return paths


def build_end_of_turn_model(tokenizer: Any, out: Path) -> Path:
    """A GPT-2 that emits the end-of-turn token ``<|im_end|>`` at every step (probability ~1 - 1e-6): its
    hidden state is constant (the final norm's weight is zero, so only its bias is left) and only the
    ``<|im_end|>`` row of the untied output head is non-zero. A sampler that stops on the end of turn
    returns one token; one that stops only on EOS (``<|endoftext|>`` here) never stops."""
    import torch
    from transformers import AutoModelForCausalLM

    build_model("gpt2", tokenizer, out, tie_word_embeddings=False)
    model = AutoModelForCausalLM.from_pretrained(str(out))
    eot = tokenizer.convert_tokens_to_ids(IM_END)
    with torch.no_grad():
        v = torch.randn(HIDDEN, generator=torch.Generator().manual_seed(0))
        model.transformer.ln_f.weight.zero_()
        model.transformer.ln_f.bias.copy_(v)
        model.lm_head.weight.zero_()
        model.lm_head.weight[eot] = 30.0 * v / v.dot(v)  # logit 30 for <|im_end|>, 0 for every other token
    model.save_pretrained(str(out))
    return out
