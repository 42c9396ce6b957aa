"""Supervised fine-tuning and base-model pretraining: one causal-LM loop on :mod:`rlhf.engine`.

- ``rlhf sft``: a model (``--model``, a local dir or hub id) fine-tuned on prompt/completion, text or chat
  data; by default the loss is on the completion (assistant) tokens only. Reports the held-out completion
  loss before and after (``eval/loss`` at step 0 is the starting model's).
- ``rlhf pretrain``: a tiny Llama/GPT-2 built from a tokenizer directory and trained on a text corpus with
  the full LM loss. Reports held-out perplexity (``eval/perplexity``).

The loss is the mean negative log-likelihood of the target tokens of an optimizer step's global batch:
``-sum(log p(x_{t+1} | x_{<=t}) * response_mask[:, 1:]) / (target tokens of every micro-batch of every
process)`` (:meth:`rlhf.engine.Run.accumulate` with ``count_fn``), so gradient accumulation and data
parallelism give the same update as one big batch; the shift and the mask alignment happen in
:func:`rlhf.sequence.sequence_logprobs`, nowhere else.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import torch

from rl_core.infra.config import check, check_positive, option, paired_default
from rl_core.masked import masked_mean, masked_sum
from rlhf.adapters import BASE_MODEL_DIR, base_dtype, prepare_for_training, starting_model
from rlhf.data import DataStats, Format, LMCollator, Truncation, build_lm_dataset
from rlhf.engine import TOKENS_KEY, TrainConfig, data_metrics, start_run
from rlhf.models import build_tiny_lm, count_parameters, fit_max_length, load_causal_lm, load_tokenizer
from rlhf.sequence import sequence_logprobs, shift_mask


# ----------------------------------------------------------------------------- configs
@dataclass
class LMDataConfig(TrainConfig):
    """The data fields shared by SFT and pretraining (not a command of its own)."""

    train_data: str = option("runs/sentiment/task/sft_train.jsonl",
                             "training data: a .jsonl/.json/.csv/.parquet file, a save_to_disk dir or a hub name")
    eval_data: str | None = option("runs/sentiment/task/sft_test.jsonl", "held-out data (same kinds); null = none")
    train_split: str = option("train", "split of train_data (save_to_disk DatasetDicts and hub data sets)")
    eval_split: str = option("test", "split of eval_data (save_to_disk DatasetDicts and hub data sets)")
    format: Format = option("auto", "auto (from the fields), prompt_completion, text or messages")
    completion_only_loss: bool = option(True, "loss on completion / assistant tokens only (text: every token)")
    max_length: int = option(128, "maximum tokens per example (prompt + completion + EOS)")
    truncation: Truncation = option("truncate", "over-long examples: error, drop, or truncate (cut the completion; "
                                    "an example whose prompt leaves no room is dropped)")
    group_by_length: bool = option(True, "batch examples of similar length together (transformers' "
                                   "group_by_length; ~1.6x less padding compute on the sentiment data)")
    eval_batch_size: int = option(64, "examples per evaluation batch per process")
    max_eval_examples: int = option(0, "evaluate on at most this many held-out examples (0 = all)")

    def __post_init__(self) -> None:
        super().__post_init__()
        check_positive(self, "max_length", "eval_batch_size")
        check_positive(self, "max_eval_examples", allow_zero=True)
        check(self.max_length >= 2, f"max_length must be >= 2, got {self.max_length}")


@dataclass
class SFTConfig(LMDataConfig):
    """``rlhf sft``: fine-tune a causal LM on demonstrations."""

    output_dir: str = option("runs/sentiment/sft", "directory for checkpoints, metrics, the final model, summary")
    model: str = option("runs/sentiment/base", "model to fine-tune: a local directory or a hub id")
    lr: float = option(5e-4, "peak learning rate (AdamW)")


@dataclass
class PretrainConfig(LMDataConfig):
    """``rlhf pretrain``: build a tiny causal LM from a tokenizer and train it on a text corpus."""

    output_dir: str = option("runs/sentiment/base", "directory for checkpoints, metrics, the final model, summary")
    train_data: str = option("runs/sentiment/task/corpus_train.jsonl", "training text corpus ({'text'} rows)")
    eval_data: str | None = option("runs/sentiment/task/corpus_test.jsonl", "held-out corpus for perplexity")
    format: Format = option("text", "auto, prompt_completion, text or messages (text: full LM loss)")
    tokenizer: str = option("runs/sentiment/task/tokenizer", "tokenizer directory (or hub id) the model is sized to")
    arch: Literal["llama", "gpt2"] = option("llama", "architecture of the tiny model")
    hidden_size: int = option(128, "model width")
    num_layers: int = option(4, "transformer layers")
    num_heads: int = option(4, "attention heads (hidden_size must be divisible by it)")
    intermediate_size: int = option(512, "MLP width")
    max_position_embeddings: int = option(128, "longest sequence the model can take (>= max_length)")

    def __post_init__(self) -> None:
        super().__post_init__()
        check_positive(self, "hidden_size", "num_layers", "num_heads", "intermediate_size", "max_position_embeddings")
        check(self.hidden_size % self.num_heads == 0,
              f"hidden_size {self.hidden_size} must be divisible by num_heads {self.num_heads}")
        check(self.max_position_embeddings >= self.max_length,
              f"max_position_embeddings {self.max_position_embeddings} must be >= max_length {self.max_length}")


# ----------------------------------------------------------------------------- loss and evaluation
def lm_loss(model: torch.nn.Module, batch: dict[str, torch.Tensor], reduction: Literal["mean", "sum"] = "mean"
            ) -> tuple[torch.Tensor, dict[str, float]]:
    """Mean (or summed) NLL over the batch's target tokens, and the token count for throughput."""
    logprobs, mask = sequence_logprobs(model, batch["input_ids"], batch["attention_mask"], batch["response_mask"])
    nll = -(masked_sum(logprobs, mask) if reduction == "sum" else masked_mean(logprobs, mask))
    return nll, {TOKENS_KEY: float(batch["attention_mask"].sum())}


def target_tokens(batch: dict[str, torch.Tensor]) -> float:
    """The number of loss tokens of a batch (the targets of :func:`lm_loss`, after the shift)."""
    return float(shift_mask(batch["response_mask"] * batch["attention_mask"]).sum())


def lm_eval_sums(model: torch.nn.Module, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Per-example summed NLL of the target tokens and their number (``[B]`` each)."""
    logprobs, mask = sequence_logprobs(model, batch["input_ids"], batch["attention_mask"], batch["response_mask"])
    return {"nll": -masked_sum(logprobs, mask, dim=-1), "tokens": mask.sum(-1)}


def eval_metrics(totals: dict[str, float]) -> dict[str, float]:
    """``eval/loss`` (mean NLL per target token) and ``eval/perplexity`` from :func:`lm_eval_sums` totals."""
    loss = totals["nll"] / max(totals["tokens"], 1.0)
    return {"eval/loss": loss, "eval/perplexity": math.exp(min(loss, 50.0)), "eval/tokens": totals["tokens"]}


# ----------------------------------------------------------------------------- the stages
def train_sft(cfg: SFTConfig, resume: bool = False) -> dict[str, Any]:
    """Fine-tune ``cfg.model`` on ``cfg.train_data``; returns the summary (also in summary.json)."""
    return _train_causal_lm(cfg, resume=resume, stage="sft")


def train_pretrain(cfg: PretrainConfig, resume: bool = False) -> dict[str, Any]:
    """Build a tiny model for ``cfg.tokenizer`` and train it on ``cfg.train_data``; returns the summary."""
    return _train_causal_lm(cfg, resume=resume, stage="pretrain")


def load_model(cfg: SFTConfig | PretrainConfig, out_dir: Path | None = None, write: bool = True,
               sharded: bool = False) -> tuple[Any, torch.nn.Module]:
    """``(tokenizer, model)``: the tokenizer (pad != EOS, right padding for training) and the model, loaded for
    SFT or built for pretraining; its positions must hold ``max_length`` tokens. With LoRA (``cfg.peft``) a fresh
    adapter is put on it (``out_dir`` holds a merged starting model when ``model`` is an adapter directory)."""
    if isinstance(cfg, PretrainConfig):
        tokenizer = load_tokenizer(cfg.tokenizer, padding_side="right")
        model = build_tiny_lm(tokenizer, cfg.arch, hidden_size=cfg.hidden_size, num_layers=cfg.num_layers,
                              num_heads=cfg.num_heads, intermediate_size=cfg.intermediate_size,
                              max_position_embeddings=cfg.max_position_embeddings)
    else:
        tokenizer = load_tokenizer(cfg.model, padding_side="right")
        model = load_causal_lm(cfg.model, tokenizer)
        model = starting_model(model, cfg.model, cfg.peft, Path(out_dir or cfg.output_dir) / BASE_MODEL_DIR, tokenizer,
                               write=write)
    model = prepare_for_training(model, cfg.peft, gradient_checkpointing=cfg.gradient_checkpointing,
                                 base_dtype=base_dtype(cfg.peft, cfg.precision, sharded))
    return tokenizer, model


def load_data(cfg: SFTConfig | PretrainConfig, tokenizer: Any
              ) -> tuple[list[dict[str, Any]], list[dict[str, Any]] | None, DataStats, DataStats | None]:
    """``(train_set, eval_set, train_stats, eval_stats)``: validated, tokenised examples (masks: completion /
    assistant / all tokens), truncated explicitly; the eval set sorted by length (its totals do not depend on
    the order, its padding does)."""
    data_kw = dict(format=cfg.format, max_length=cfg.max_length, truncation=cfg.truncation,
                   completion_only_loss=cfg.completion_only_loss, skip_invalid=cfg.skip_invalid)
    train_set, train_stats = build_lm_dataset(cfg.train_data, tokenizer, split=cfg.train_split, **data_kw)
    eval_data = paired_default(cfg, "eval_data", "train_data")  # the task's held-out file only with its train file
    eval_set, eval_stats = (build_lm_dataset(eval_data, tokenizer, split=cfg.eval_split, **data_kw)
                            if eval_data else (None, None))
    if eval_set is not None:
        eval_set = sorted(eval_set[: cfg.max_eval_examples or None], key=lambda x: len(x["input_ids"]))
    return train_set, eval_set, train_stats, eval_stats


def _train_causal_lm(cfg: SFTConfig | PretrainConfig, *, resume: bool, stage: str) -> dict[str, Any]:
    # 1. run context: accelerator, seeds, output dir, the checkpoint to resume from (if any)
    run = start_run(cfg, stage=stage, resume=resume)

    # 2. tokenizer and model: loaded for SFT, built for pretraining
    tokenizer, model = load_model(cfg, run.out, write=run.is_main, sharded=run.sharded)
    run.print(f"{stage}: {count_parameters(model):,} parameters")
    cfg = fit_max_length(cfg, model, tokenizer)  # sequences longer than the model's positions are cut to them

    # 3. data: validate, tokenise (masks: completion / assistant / all tokens), truncate explicitly
    train_set, eval_set, train_stats, eval_stats = load_data(cfg, tokenizer)
    collate = LMCollator(tokenizer.pad_token_id, padding_side="right")
    train_dl = run.dataloader(train_set, collate, shuffle=True, lengths=[len(x["input_ids"]) for x in train_set])
    eval_dl = run.dataloader(eval_set, collate, batch_size=cfg.eval_batch_size) if eval_set else None

    # 4. optimiser and schedule, accelerate preparation, then --resume restores weights/optimiser/RNG/position
    model, optimizer, train_dl, eval_dl, scheduler = run.setup_training(model, train_dl, eval_dl)

    def evaluate() -> dict[str, float]:
        return eval_metrics(run.evaluate(model, eval_dl, lm_eval_sums)) if eval_dl is not None else {}

    # 5. the starting model on held-out data (step 0: the base model's loss, for comparison) and the data counts
    initial = run.initial_evaluation(evaluate, data_metrics(train_stats, "examples"))

    # 6. train: accumulate micro-batches, clip + guard + step, log, evaluate and checkpoint periodically
    for micro_batches in run.train_steps(train_dl):
        # summed NLL / the step's global target-token count: the same mean over every target token of the
        # global batch whatever its split into micro-batches and processes (exact under data parallelism)
        stats = run.accumulate(model, micro_batches, lambda batch: lm_loss(model, batch, "sum"),
                               count_fn=target_tokens)
        stats |= run.optimizer_step(model, optimizer, scheduler)
        run.track(stats)
        if eval_dl is not None and run.due(cfg.eval_every):
            run.log(evaluate())
        if run.due(cfg.save_every):
            run.save_checkpoint()

    # 7. the stage epilogue (final checkpoint, held-out evaluation), the plain HF model directory and summary.json
    final = run.final_evaluation(evaluate)
    summary: dict[str, Any] = {
        "num_parameters": count_parameters(run.unwrap(model)),
        "train_loss": run.last_train_metrics.get("train/loss"),
        "data": {"train": train_stats.as_dict(), "eval": eval_stats.as_dict() if eval_stats else None},
    }
    if final:
        summary.update(eval_loss=final["eval/loss"], eval_perplexity=final["eval/perplexity"],
                       initial_eval_loss=initial.get("eval/loss"), initial_eval_perplexity=initial.get("eval/perplexity"))
    return run.finish(model, tokenizer, summary)
