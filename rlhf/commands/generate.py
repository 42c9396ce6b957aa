"""``rlhf generate``: batched, seeded sampling from a model directory (or hub id) with the project's one sampler.

Prompts are read by :func:`rlhf.sampling.load_prompts` (chat prompts rendered with the chat template, as PPO and
evaluation render them), encoded exactly as training encodes them (no special tokens added) and LEFT-padded, so
every row continues right after its last prompt token. One ``torch.Generator`` seeded with ``seed`` draws the
whole run (:func:`rlhf.sampling.sample_responses`, the KV-cache sampler PPO and evaluation use), so the output is a
function of the seed and the batch size. ``temperature: 0`` is greedy decoding.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path

import torch

from rl_core.infra.config import UserError, check_positive, option
from rl_core.infra.runs import atomic_write_text
from rlhf.models import load_causal_lm, load_tokenizer
from rlhf.sampling import SamplingConfig, Samples, load_prompts, render_prompt, sample_responses


@dataclass
class GenerateConfig(SamplingConfig):
    """``rlhf generate``: sample completions for one prompt or a file of prompts."""

    model: str = option("runs/sentiment/sft", "model directory or hub id")
    prompt: str | None = option(None, "one prompt (or use prompts_file)")
    prompts_file: str | None = option(None, "data file with a 'prompt' field per row (.jsonl, .json, .csv, ...)")
    prompts_split: str = option("train", "split of prompts_file (save_to_disk DatasetDicts and hub data sets)")
    output_file: str | None = option(None, "write JSON lines {'prompt','completion'} here instead of stdout")
    num_samples: int = option(1, "completions per prompt")
    batch_size: int = option(64, "prompts per sampling batch")
    max_prompts: int = option(0, "use at most this many prompts from prompts_file (0 = all)")
    seed: int = option(0, "sampling seed")
    skip_invalid: bool = option(False, "drop invalid rows of prompts_file instead of stopping")

    def __post_init__(self) -> None:
        super().__post_init__()
        check_positive(self, "num_samples", "batch_size")
        check_positive(self, "max_prompts", allow_zero=True)


def run_generate(cfg: GenerateConfig) -> Samples:
    """Load the model, read the prompts, sample, and write JSON lines to stdout or ``output_file``."""
    # 1. model and tokenizer (left padding for generation)
    if (cfg.prompt is None) == (cfg.prompts_file is None):
        raise UserError("give exactly one of --prompt TEXT and --prompts_file FILE")
    if cfg.prompt is not None and not cfg.prompt.strip():
        raise UserError("--prompt is empty")
    tokenizer = load_tokenizer(cfg.model, padding_side="left")
    model = load_causal_lm(cfg.model, tokenizer)
    if torch.cuda.is_available():
        model = model.to("cuda")

    # 2. prompts: exactly one of --prompt and --prompts_file
    if cfg.prompt is not None:
        prompts = [render_prompt(cfg.prompt, tokenizer)]
    else:
        prompts = load_prompts(cfg.prompts_file, tokenizer, split=cfg.prompts_split, skip_invalid=cfg.skip_invalid,
                               max_prompts=cfg.max_prompts, what="prompts_file")

    # 3. sample (num_samples per prompt, one seeded stream for the whole run) and write
    expanded = [p for p in prompts for _ in range(cfg.num_samples)]
    samples = sample_responses(model, tokenizer, expanded, **cfg.sampling_kwargs(), batch_size=cfg.batch_size,
                               seed=cfg.seed)
    lines = "".join(json.dumps({"prompt": p, "completion": c}, ensure_ascii=False) + "\n"
                    for p, c in zip(samples.prompts, samples.responses))
    if cfg.output_file:
        atomic_write_text(Path(cfg.output_file), lines)
        print(f"wrote {len(samples.responses)} completions to {cfg.output_file} ({sum(samples.ended)} ended with EOS)",
              file=sys.stderr)
    else:
        sys.stdout.write(lines)
        sys.stdout.flush()
    return samples
