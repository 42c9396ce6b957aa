"""``rlhf kto``: Kahneman-Tversky Optimization on unpaired, labelled responses (Ethayarajh et al. 2024).

KTO learns from thumbs-up / thumbs-down data: single ``{prompt, completion, label}`` rows (TRL's unpaired
preference format; ``label`` true = desirable), no pairs needed. A preference-pair source (``{prompt, chosen,
rejected}``, any format ``rlhf dpo`` reads) is accepted too and unpaired as TRL's ``unpair_preference_dataset``
does: each pair gives its chosen response labelled desirable and its rejected one labelled undesirable.

Each micro-batch: one policy forward (with gradient) on the examples, and, without gradient, the policy on the
MISMATCHED examples (prompt i with completion i-1 of the same batch, TRL's rotation), which estimates the
reference point ``z0 = KL(pi || ref)``, and the frozen reference on both; then
:func:`rl_core.preference.kto_loss` (``loss_type`` ``kto`` or ``apo_zero_unpaired``; ``desirable_weight`` /
``undesirable_weight``, paper eq. 8: keep ``w_d n_d / (w_u n_u)`` in [1, 4/3]).

Metrics (TRL's names): ``train/loss``, ``kl`` (z0), ``rewards/chosen`` and ``rewards/rejected`` (mean implicit
reward ``beta * (log pi - log ref)`` over the desirable, resp. undesirable, examples), ``rewards/margins``,
``logps/chosen``, ``logps/rejected``; the same under ``eval/`` on held-out examples. The output layout is
``rlhf dpo``'s (final model, ``models/step-NNNNNNN``, ``checkpoints/``), so ``rlhf evaluate`` and the pipeline
read it the same way.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any, Literal

import torch

from rl_core.infra.config import ConfigError, check, check_positive, option, paired_default
from rl_core.preference import KTO_KINDS, kto_loss
from rlhf.data import DataError, Truncation, load_rows, pad_sequences, read_records
from rlhf.engine import TOKENS_KEY, TrainConfig, data_metrics, start_run
from rlhf.models import (FROZEN_DTYPE_HELP, FrozenDtype, count_parameters, disable_dropout, fit_max_length,
                         load_causal_lm, load_frozen_lm, load_tokenizer, save_model_atomic)
from rlhf.pairs import encode_prompt_response, fit_to_length, load_preference_rows
from rlhf.sequence import summed_logprobs

LossType = Literal["kto", "apo_zero_unpaired"]
MODELS_DIR = "models"
STAT_NAMES = ("kl", "rewards/chosen", "rewards/rejected", "rewards/margins", "logps/chosen", "logps/rejected")
UNPAIRED_FIELDS = {"prompt": "text_or_messages", "completion": "text_or_messages", "label": "bool"}


@dataclass
class KTOConfig(TrainConfig):
    """``rlhf kto``: KTO of a causal LM on desirable / undesirable responses."""

    output_dir: str = option("runs/sentiment/kto", "directory for checkpoints, metrics, models and summary.json")
    model: str = option("runs/sentiment/sft", "policy initialisation and frozen reference: a local directory or hub id")
    train_data: str = option("runs/sentiment/preferences/train.jsonl", "{prompt, completion, label} rows, or "
                             "preference pairs (unpaired: chosen = desirable, rejected = undesirable)")
    eval_data: str | None = option("runs/sentiment/preferences/test.jsonl", "held-out examples (same formats); "
                                   "null = none")
    train_split: str = option("train", "split of train_data (save_to_disk DatasetDicts and hub data sets)")
    eval_split: str = option("test", "split of eval_data")
    max_length: int = option(128, "maximum tokens per sequence (prompt + completion + EOS)")
    truncation: Truncation = option("truncate", "over-long examples: error, drop, or truncate (prompt from the "
                                    "left, then the completion's tail)")
    beta: float = option(0.1, "KTO's beta: scale of the implicit reward; higher stays closer to the reference")
    ref_dtype: FrozenDtype = option("fp32", FROZEN_DTYPE_HELP)
    loss_type: LossType = option("kto", "kto (Ethayarajh et al. 2024, eq. 7, reference point z0) or "
                                 "apo_zero_unpaired (D'Oosterlinck et al. 2024; no z0)")
    desirable_weight: float = option(1.0, "weight of the desirable examples' losses (lambda_D)")
    undesirable_weight: float = option(1.0, "weight of the undesirable examples' losses (lambda_U)")
    eval_batch_size: int = option(64, "examples per evaluation batch per process")
    max_eval_examples: int = option(0, "evaluate on at most this many held-out examples (0 = all)")
    save_models: bool = option(True, "save the policy as an HF directory in models/step-NNNNNNN every save_every "
                               "steps and at the end")
    lr: float = option(5e-5, "peak learning rate (AdamW)")
    batch_size: int = option(32, "examples per micro-batch per process (the mismatched-pair KL needs >= 2)")
    lr_scheduler: str = option("linear", "transformers.get_scheduler name: linear, cosine, constant, ...")
    warmup_ratio: float = option(0.1, "fraction of the steps spent warming the learning rate up from 0")
    log_every: int = option(5, "log training metrics every N steps")

    def __post_init__(self) -> None:
        super().__post_init__()
        check_positive(self, "max_length", "eval_batch_size")
        check_positive(self, "max_eval_examples", allow_zero=True)
        check(self.max_length >= 2, f"max_length must be >= 2, got {self.max_length}")
        check(self.batch_size >= 2, "batch_size must be >= 2 (KTO's KL term pairs each prompt with another "
              "example's completion)")
        zero = torch.zeros(1)
        try:  # beta, loss_type and the weights have one set of rules, the loss's own
            kto_loss(zero, zero, torch.ones(1), self.beta, desirable_weight=self.desirable_weight,
                     undesirable_weight=self.undesirable_weight, kind=self.loss_type)
        except ValueError as e:
            raise ConfigError(f"{e} (loss_type {self.loss_type})") from None
        assert self.loss_type in KTO_KINDS


# ----------------------------------------------------------------------------- data
def load_unpaired_rows(source: str, *, split: str, skip_invalid: bool) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """``(rows, stats)``: ``{prompt, completion, label}`` rows of ``source``; a pair source is unpaired."""
    records = read_records(source, split)
    first = next((r.value for r in records if r.value is not None), {}) or {}
    if "chosen" in first and "completion" not in first:
        pairs = load_preference_rows(source, split=split, skip_invalid=skip_invalid)
        rows = [{"prompt": p["prompt"], "completion": p[side], "label": side == "chosen"}
                for p in pairs.pairs for side in ("chosen", "rejected")]
        return rows, {"source": str(source), "format": "pairs", "rows_read": pairs.n_read,
                      "rows_invalid": pairs.n_invalid}
    rows = load_rows(source, fields=UNPAIRED_FIELDS, split=split, skip_invalid=skip_invalid, records=records)
    return list(rows.rows), {"source": str(source), "format": "unpaired", "rows_read": rows.n_read,
                             "rows_invalid": rows.n_invalid}


def build_kto_dataset(source: str, tokenizer: Any, *, split: str = "train", max_length: int = 128,
                      truncation: Truncation = "truncate", skip_invalid: bool = False
                      ) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Tokenised ``{"prompt_ids", "completion_ids", "label"}`` examples (completion ids end with EOS; the
    encoding of :func:`rlhf.pairs.encode_prompt_response`), truncated explicitly, and their stats."""
    rows, stats = load_unpaired_rows(source, split=split, skip_invalid=skip_invalid)
    examples, truncated, dropped = [], 0, 0
    for row in rows:
        p, c = encode_prompt_response(tokenizer, row["prompt"], row["completion"])
        if len(p) + len(c) > max_length:
            if truncation == "error":
                raise DataError(f"{source}: an example of {len(p) + len(c)} tokens is longer than max_length "
                                f"{max_length} (set truncation: truncate or drop, or raise max_length)")
            if truncation == "drop":
                dropped += 1
                continue
            p, (c,) = fit_to_length(p, [c], max_length)
            truncated += 1
        examples.append({"prompt_ids": p, "completion_ids": c, "label": bool(row["label"])})
    if truncated or dropped:  # as the other stages' data sets say it
        print(f"note: {source}: {truncated} examples truncated and {dropped} dropped at max_length {max_length} "
              f"(truncation: {truncation})", file=sys.stderr, flush=True)
    if not examples:
        raise DataError(f"{source}: no examples left after truncation at max_length {max_length}")
    n_good = sum(ex["label"] for ex in examples)
    stats.update(examples=len(examples), desirable=n_good, undesirable=len(examples) - n_good, truncated=truncated,
                 dropped_too_long=dropped, tokens=sum(len(ex["prompt_ids"]) + len(ex["completion_ids"])
                                                      for ex in examples))
    return examples, stats


@dataclass
class KTOCollator:
    """Pads examples into ``input_ids``, ``attention_mask``, ``response_mask`` ``[B, T]`` and ``label`` ``[B]``, and
    the mismatched examples into ``kl_input_ids``, ``kl_attention_mask``, ``kl_response_mask``: prompt i with
    completion i-1 of the batch (TRL's rotation ``(x_1, y_n), (x_2, y_1), ..., (x_n, y_{n-1})``), cut to
    ``max_length`` like the examples."""

    pad_token_id: int
    max_length: int

    def __call__(self, examples: list[dict[str, Any]]) -> dict[str, torch.Tensor]:
        n = len(examples)
        out: dict[str, torch.Tensor] = {"label": torch.tensor([ex["label"] for ex in examples], dtype=torch.bool)}
        kl = []
        for i, ex in enumerate(examples):
            p, (c,) = fit_to_length(ex["prompt_ids"], [examples[(i - 1) % n]["completion_ids"]], self.max_length)
            kl.append((p, c))
        for prefix, seqs in (("", [(ex["prompt_ids"], ex["completion_ids"]) for ex in examples]), ("kl_", kl)):
            ids = [[*p, *c] for p, c in seqs]
            out[f"{prefix}input_ids"] = pad_sequences(ids, self.pad_token_id, "right")
            out[f"{prefix}attention_mask"] = pad_sequences([[1] * len(s) for s in ids], 0, "right")
            out[f"{prefix}response_mask"] = pad_sequences([[0] * len(p) + [1] * len(c) for p, c in seqs], 0, "right")
        return out


def example_length(example: dict[str, Any]) -> int:
    return len(example["prompt_ids"]) + len(example["completion_ids"])


# ----------------------------------------------------------------------------- the loss of a batch
def kto_batch_loss(policy: torch.nn.Module, reference: torch.nn.Module, batch: dict[str, torch.Tensor], *,
                   beta: float, loss_type: str, desirable_weight: float = 1.0, undesirable_weight: float = 1.0
                   ) -> tuple[torch.Tensor, dict[str, float]]:
    """KTO loss of one collated batch: the policy with gradient on the examples; policy and reference without
    gradient on the mismatched examples (z0), the reference on the examples."""

    def logps(model: torch.nn.Module, prefix: str = "") -> torch.Tensor:
        return summed_logprobs(model, batch[f"{prefix}input_ids"], batch[f"{prefix}attention_mask"],
                               batch[f"{prefix}response_mask"])

    policy_logps = logps(policy)
    with torch.no_grad():
        policy_kl, ref_logps, ref_kl = logps(policy, "kl_"), logps(reference), logps(reference, "kl_")
    return kto_loss(policy_logps, ref_logps, batch["label"], beta, policy_kl_logps=policy_kl, ref_kl_logps=ref_kl,
                    desirable_weight=desirable_weight, undesirable_weight=undesirable_weight, kind=loss_type)


# ----------------------------------------------------------------------------- the stage
def train_kto(cfg: KTOConfig, resume: bool = False) -> dict[str, Any]:
    """Train ``cfg.model`` with KTO on ``cfg.train_data``; returns the summary (also in summary.json)."""
    # 1. run context: accelerator, seeds, output dir, the checkpoint to resume from (if any)
    run = start_run(cfg, stage="kto", resume=resume)
    if cfg.save_models:
        run.require_full_weights("save_models (intermediate models written by the main process; set it false)")

    # 2. tokenizer, policy and the same starting model frozen as the reference; dropout off in both (as TRL)
    tokenizer = load_tokenizer(cfg.model, padding_side="right")
    policy = load_causal_lm(cfg.model, tokenizer)
    reference = load_frozen_lm(cfg.model, tokenizer, cfg.ref_dtype, run.accelerator.device)
    disable_dropout(policy)
    disable_dropout(reference)
    run.print(f"kto: {count_parameters(policy):,} parameters, loss_type {cfg.loss_type}, beta {cfg.beta}")

    # 3. data: unpaired examples (pairs are unpaired), tokenised as prompt ids + completion ids + EOS, cut to the
    #    model's positions where max_length is longer
    cfg = fit_max_length(cfg, policy, tokenizer)
    kw = dict(max_length=cfg.max_length, truncation=cfg.truncation, skip_invalid=cfg.skip_invalid)
    train_set, train_stats = build_kto_dataset(cfg.train_data, tokenizer, split=cfg.train_split, **kw)
    eval_data = paired_default(cfg, "eval_data", "train_data")  # the task's held-out file only with its train file
    eval_set, eval_stats = (build_kto_dataset(eval_data, tokenizer, split=cfg.eval_split, **kw)
                            if eval_data else (None, None))
    if eval_set is not None and cfg.max_eval_examples:
        eval_set = eval_set[: cfg.max_eval_examples]
    run.print(f"kto: {train_stats['desirable']} desirable and {train_stats['undesirable']} undesirable training "
              f"examples ({train_stats['format']})")
    collate = KTOCollator(tokenizer.pad_token_id, cfg.max_length)
    train_dl = run.dataloader(train_set, collate, shuffle=True, lengths=[example_length(ex) for ex in train_set])
    # held-out batches in a fixed shuffled order (z0 pairs neighbours: keep a batch's prompts mixed)
    eval_dl = run.dataloader(eval_set, collate, batch_size=cfg.eval_batch_size) if eval_set else None

    # 4. optimiser and schedule, accelerate preparation, then --resume restores weights/optimiser/RNG/position
    policy, optimizer, train_dl, eval_dl, scheduler = run.setup_training(policy, train_dl, eval_dl)

    def loss_fn(model: torch.nn.Module, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        return kto_batch_loss(model, reference, batch, beta=cfg.beta, loss_type=cfg.loss_type,
                              desirable_weight=cfg.desirable_weight, undesirable_weight=cfg.undesirable_weight)

    def eval_sums(model: torch.nn.Module, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        loss, stats = loss_fn(model, batch)
        n, good, bad = float(batch["label"].numel()), stats["n_desirable"], stats["n_undesirable"]
        vals = {"loss": loss.item() * n, "kl": stats["kl"] * n, "n": n, "n_good": good, "n_bad": bad,
                "rewards/chosen": stats["rewards/chosen"] * good, "rewards/rejected": stats["rewards/rejected"] * bad,
                "logps/chosen": stats["logps/chosen"] * good, "logps/rejected": stats["logps/rejected"] * bad}
        return {k: torch.tensor([v], dtype=torch.float64, device=batch["label"].device) for k, v in vals.items()}

    def evaluate() -> dict[str, float]:
        if eval_dl is None:
            return {}
        with torch.no_grad():
            t = run.evaluate(policy, eval_dl, eval_sums)
        n, good, bad = max(t["n"], 1.0), max(t["n_good"], 1.0), max(t["n_bad"], 1.0)
        out = {"eval/loss": t["loss"] / n, "eval/kl": t["kl"] / n,
               "eval/rewards/chosen": t["rewards/chosen"] / good, "eval/rewards/rejected": t["rewards/rejected"] / bad,
               "eval/logps/chosen": t["logps/chosen"] / good, "eval/logps/rejected": t["logps/rejected"] / bad}
        out["eval/rewards/margins"] = out["eval/rewards/chosen"] - out["eval/rewards/rejected"]
        return out

    def save_policy() -> None:
        if cfg.save_models and run.is_main:
            save_model_atomic(run.unwrap(policy), tokenizer,
                              run.out / MODELS_DIR / f"step-{run.step:07d}")
        run.accelerator.wait_for_everyone()

    def train_loss(batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        loss, stats = loss_fn(policy, batch)
        out = {k: stats[k] for k in STAT_NAMES}
        out[TOKENS_KEY] = float(batch["attention_mask"].sum())
        return loss, out

    # 5. the starting model on held-out examples (step 0: policy == reference) and the data counts
    initial = run.initial_evaluation(evaluate, data_metrics(SimpleNamespace(**train_stats), "examples"))

    # 6. train: policy forward with gradient, three no-grad forwards (z0, reference), KTO loss, step, log, save
    for micro_batches in run.train_steps(train_dl):
        stats = run.accumulate(policy, micro_batches, train_loss)
        stats |= run.optimizer_step(policy, optimizer, scheduler)
        run.track(stats)
        if eval_dl is not None and run.due(cfg.eval_every):
            run.log(evaluate())
        if run.due(cfg.save_every):
            save_policy()
            run.save_checkpoint()

    # 7. the final model dir, the stage epilogue (checkpoint, held-out evaluation), HF directory, summary.json
    save_policy()
    final = run.final_evaluation(evaluate)
    models = {"0": cfg.model}
    if cfg.save_models and (run.out / MODELS_DIR).is_dir():
        models |= {str(int(p.name.split("-")[1])): str(p) for p in sorted((run.out / MODELS_DIR).glob("step-*"))}
    summary: dict[str, Any] = {
        "num_parameters": count_parameters(run.unwrap(policy)),
        "loss_type": cfg.loss_type, "beta": cfg.beta,
        "train_loss": run.last_train_metrics.get("train/loss"), "train": run.last_train_metrics,
        "initial_eval": initial, "final_eval": final, "models": models,
        "data": {"train": train_stats, "eval": eval_stats},
        "layout": {"final_model": ".", "models": f"{MODELS_DIR}/step-NNNNNNN", "checkpoints": "checkpoints/step-NNNNNNN"},
    }
    return run.finish(policy, tokenizer, summary)

