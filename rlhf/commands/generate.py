"""``rlhf generate``: batched, seeded sampling from a model directory (or hub id) with ``model.generate``.

Prompts are encoded exactly as training encodes them (no special tokens added; :func:`rlhf.rollout.encode_prompts`)
and LEFT-padded, so every row continues right after its last prompt token. One ``torch.manual_seed(seed)``
before the first batch makes the whole output a function of the seed and the batch size; the same model
loaded in plain transformers and sampled with ``model.generate`` under the same seed gives the same tokens.

:func:`sample_completions` (texts) and :func:`generate_samples` (texts plus ids and whether EOS was reached)
are the reusable entry points for evaluation code.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch

from rl_core.infra.config import UserError, check, check_positive, option


@dataclass
class GenerateConfig:
    """``rlhf generate``: sample completions for one prompt or a file of prompts."""

    model: str = option("runs/sentiment/sft", "model directory or hub id")
    prompt: str | None = option(None, "one prompt (or use prompts_file)")
    prompts_file: str | None = option(None, "data file with a 'prompt' field per row (.jsonl, .json, .csv, ...)")
    prompts_split: str = option("train", "split of prompts_file (save_to_disk DatasetDicts and hub data sets)")
    output_file: str | None = option(None, "write JSON lines {'prompt','completion'} here instead of stdout")
    max_new_tokens: int = option(32, "most tokens sampled per completion")
    temperature: float = option(1.0, "sampling temperature; 0 = greedy decoding")
    top_k: int = option(0, "sample from the k most likely tokens only (0 = off)")
    top_p: float = option(1.0, "nucleus sampling: smallest set with this probability mass (1 = off)")
    num_samples: int = option(1, "completions per prompt")
    batch_size: int = option(64, "prompts per generate() call")
    max_prompts: int = option(0, "use at most this many prompts from prompts_file (0 = all)")
    seed: int = option(0, "sampling seed")
    skip_invalid: bool = option(False, "drop invalid rows of prompts_file instead of stopping")

    def __post_init__(self) -> None:
        check_positive(self, "max_new_tokens", "num_samples", "batch_size")
        check_positive(self, "temperature", "top_k", "max_prompts", allow_zero=True)
        check(0.0 < self.top_p <= 1.0, f"top_p must be in (0, 1], got {self.top_p!r}")


@dataclass
class Sample:
    """One sampled completion: its text, token ids (up to and including EOS) and whether EOS was reached."""

    prompt: str
    completion: str
    completion_ids: list[int]
    finished: bool


@torch.no_grad()
def generate_samples(model: Any, tokenizer: Any, prompts: Sequence[str], *, max_new_tokens: int = 32,
                     temperature: float = 1.0, top_k: int = 0, top_p: float = 1.0, batch_size: int = 64,
                     seed: int | None = 0) -> list[Sample]:
    """Sample one completion per prompt (batched, left-padded, seeded once with ``seed``; None = don't seed).

    ``temperature=0`` is greedy decoding. The model is put in eval mode for sampling and restored after.
    Completions are decoded without special tokens and stop at the first EOS.
    """
    from rlhf.rollout import encode_prompts

    if tokenizer.pad_token_id is None or tokenizer.pad_token_id == tokenizer.eos_token_id:
        raise UserError("the tokenizer needs a pad token distinct from EOS (load it with rlhf.models.load_tokenizer)")
    if seed is not None:
        torch.manual_seed(seed)
    device = next(model.parameters()).device
    was_training = model.training
    model.eval()
    eos, pad = tokenizer.eos_token_id, tokenizer.pad_token_id
    sampling = dict(do_sample=True, temperature=temperature, top_k=top_k, top_p=top_p) if temperature > 0 else \
        dict(do_sample=False)
    out: list[Sample] = []
    try:
        for i in range(0, len(prompts), batch_size):
            chunk = list(prompts[i: i + batch_size])
            try:
                input_ids, attention_mask, _ = encode_prompts(tokenizer, chunk, device=device)
            except ValueError as e:
                raise UserError(f"prompts {i + 1}-{i + len(chunk)}: {e}") from None
            generated = model.generate(input_ids=input_ids, attention_mask=attention_mask,
                                       max_new_tokens=max_new_tokens, pad_token_id=pad, eos_token_id=eos, **sampling)
            for prompt, row in zip(chunk, generated[:, input_ids.shape[1]:].tolist()):
                ids = row[: row.index(eos) + 1] if eos in row else [t for t in row if t != pad]
                text = tokenizer.decode([t for t in ids if t != eos], skip_special_tokens=True).strip()
                out.append(Sample(prompt, text, ids, eos in ids))
    finally:
        model.train(was_training)
    return out


def sample_completions(model: Any, tokenizer: Any, prompts: Sequence[str], *, max_new_tokens: int = 32,
                       temperature: float = 1.0, top_k: int = 0, top_p: float = 1.0, batch_size: int = 64,
                       seed: int | None = 0) -> list[str]:
    """Completion texts for ``prompts`` (see :func:`generate_samples`)."""
    return [s.completion for s in generate_samples(model, tokenizer, prompts, max_new_tokens=max_new_tokens,
                                                   temperature=temperature, top_k=top_k, top_p=top_p,
                                                   batch_size=batch_size, seed=seed)]


def run_generate(cfg: GenerateConfig) -> list[Sample]:
    """Load the model, read the prompts, sample, and write JSON lines to stdout or ``output_file``."""
    from rl_core.infra.runs import atomic_write_text
    from rlhf.models import load_causal_lm, load_tokenizer

    # 1. prompts: exactly one of --prompt and --prompts_file
    if (cfg.prompt is None) == (cfg.prompts_file is None):
        raise UserError("give exactly one of --prompt TEXT and --prompts_file FILE")
    if cfg.prompt is not None:
        if not cfg.prompt.strip():
            raise UserError("--prompt is empty")
        prompts = [cfg.prompt]
    else:
        from rlhf.data import load_rows

        rows = load_rows(cfg.prompts_file, fields={"prompt": "text"}, split=cfg.prompts_split,
                         skip_invalid=cfg.skip_invalid)
        prompts = [r["prompt"] for r in rows.rows]
        if cfg.max_prompts:
            prompts = prompts[: cfg.max_prompts]

    # 2. model and tokenizer (left padding for generation)
    tokenizer = load_tokenizer(cfg.model, padding_side="left")
    model = load_causal_lm(cfg.model, tokenizer)
    if torch.cuda.is_available():
        model = model.to("cuda")

    # 3. sample (num_samples per prompt, one seed for the whole run) and write
    expanded = [p for p in prompts for _ in range(cfg.num_samples)]
    samples = generate_samples(model, tokenizer, expanded, max_new_tokens=cfg.max_new_tokens,
                               temperature=cfg.temperature, top_k=cfg.top_k, top_p=cfg.top_p,
                               batch_size=cfg.batch_size, seed=cfg.seed)
    lines = "".join(json.dumps({"prompt": s.prompt, "completion": s.completion}, ensure_ascii=False) + "\n"
                    for s in samples)
    if cfg.output_file:
        from pathlib import Path

        atomic_write_text(Path(cfg.output_file), lines)
        finished = sum(s.finished for s in samples)
        print(f"wrote {len(samples)} completions to {cfg.output_file} ({finished} ended with EOS)", file=sys.stderr)
    else:
        sys.stdout.write(lines)
        sys.stdout.flush()
    return samples
