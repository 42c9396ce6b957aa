"""``rlhf reward``: train a Bradley-Terry reward model on preference pairs, on :mod:`rlhf.engine`.

The model is the transformer of a given LM (typically the SFT model) with a new linear head read at the last
real token: ``AutoModelForSequenceClassification(num_labels=1)`` (:func:`rlhf.models.load_reward_model`),
saved as such, so plain transformers and TRL load the result. The loss
(:func:`rl_core.preference.bradley_terry_loss`; Ouyang et al. 2022, eq. 1) is

    -log sigmoid(r(x, y_chosen) - r(x, y_rejected) - margin) + center_coef * (r_chosen + r_rejected)^2

Each micro-batch is ONE forward pass: one row per pair with the prompt computed once
(:func:`rlhf.sequence.shared_prompt_layout`) where the model supports it, else ``[chosen; rejected]`` stacked to
``[2B, T]`` (:func:`rlhf.pairs.concat_pairs`). Where responses recur across pairs (all pairs of K responses per
prompt, as ``rlhf preferences --pairing all`` writes), ``group_responses`` batches the pairs that share them
together and runs each distinct response once per batch (InstructGPT's batching): the K(K-1)/2 comparisons of a
prompt cost K responses' forward, about 2x the pairs/s on the demo's pairs of 4 responses per prompt.

Metrics use TRL's RewardTrainer names: ``train/accuracy``, ``train/margin``, ``train/mean_reward``,
``train/min_reward``, ``train/max_reward`` (and ``eval/...`` on the held-out pairs every ``eval_every`` steps, at
the start and at the end). When ``gold_eval_data`` names rows of
``{prompt, response, score}`` (fresh policy samples with their gold scores, as ``rlhf preferences`` writes),
``eval/gold_pearson`` is the Pearson correlation of the reward model's scores with the gold scores (and
``eval/utility_pearson`` with the annotators' utility, where the rows carry it: when annotators prefer more than
the gold score, a perfect model of them correlates with gold only as well as their utility does). When the
held-out pairs carry ``p_chosen`` (simulated annotators), ``eval/bayes_accuracy`` = mean(max(p, 1 - p)) is the
accuracy ceiling of any reward model on them (in expectation over the annotators' draws), and
``eval/expected_accuracy`` = mean(p if the model prefers the chosen response else 1 - p) is the model's accuracy in
the same expectation: the like-for-like comparison (``eval/accuracy`` counts this one draw of labels).
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import torch

from rl_core.infra.config import UserError, check, check_positive, option, paired_default
from rl_core.preference import bradley_terry_loss
from rlhf.adapters import BASE_MODEL_DIR, base_dtype, prepare_for_training, starting_model
from rlhf.data import DataError, Truncation, load_rows
from rlhf.engine import TOKENS_KEY, Run, TrainConfig, data_metrics, start_run
from rlhf.evaluation import pearson
from rlhf.fast_forward import classifier_scores
from rlhf.models import count_parameters, fit_max_length, load_reward_model, load_tokenizer
from rlhf.pairs import (
    PreferenceCollator,
    PreferenceStats,
    ResponseCoverCollator,
    accumulate_pairs,
    batch_pairs,
    build_preference_dataset,
    concat_pairs,
    encode_prompt_response,
    fit_to_length,
    load_preference_rows,
    pair_loader,
    pair_values,
    pair_widths,
)
from rlhf.reward_model import reward_scores, score_sequences
from rlhf.sequence import core_model, shared_prompt_layout, supports_shared_prompt


@dataclass
class RewardConfig(TrainConfig):
    """``rlhf reward``: fit a scalar reward model to preference pairs."""

    output_dir: str = option("runs/sentiment/reward", "directory for checkpoints, metrics, the final model, summary")
    model: str = option("runs/sentiment/sft", "LM to initialise from (local dir or hub id; its LM head is replaced "
                        "by a scalar head), or a reward model to continue training")
    train_data: str = option("runs/sentiment/preferences/train.jsonl",
                             "preference pairs (prompt/chosen/rejected or implicit-prompt chosen/rejected): a "
                             ".jsonl/.json/.csv/.parquet file, a save_to_disk dir or a hub name")
    eval_data: str | None = option("runs/sentiment/preferences/test.jsonl", "held-out pairs (same kinds); null = none")
    gold_eval_data: str | None = option(None, "rows {prompt, response, score} of fresh samples with gold scores: "
                                        "reports eval/gold_pearson; null = none")
    train_split: str = option("train", "split of train_data (save_to_disk DatasetDicts and hub data sets)")
    eval_split: str = option("test", "split of eval_data (save_to_disk DatasetDicts and hub data sets)")
    lr: float = option(1e-3, "peak learning rate (AdamW); 1e-3 suits the embedded task's ~1M-parameter models, "
                       "use ~1e-5 to 1e-4 for models of 100M+ parameters")
    num_epochs: int = option(2, "passes over the training pairs (when max_steps is 0)")
    margin: float = option(0.0, "margin m in -log sigmoid(r_c - r_r - m); a 'margin' column in the data wins")
    center_coef: float = option(0.0, "reward-centring coefficient: + center_coef * mean((r_c + r_r)^2) "
                                "(Eisenstein et al. 2023; e.g. 0.01)")
    max_length: int = option(128, "maximum tokens of prompt + response + EOS")
    truncation: Truncation = option("truncate", "over-long pairs: error, drop, or truncate (prompt from the left "
                                    "first, then the responses' tails)")
    group_by_length: bool = option(True, "batch pairs of similar length together (less padding, ~1.5x faster on "
                                   "the sentiment pairs); the order is still a seeded shuffle per epoch")
    group_responses: bool = option(True, "where responses recur across pairs (all pairs of K responses per prompt), "
                                   "batch the pairs that share them together and run each distinct response once "
                                   "per batch: all K(K-1)/2 comparisons of a prompt from K sequences, as InstructGPT "
                                   "trains its reward model (about 2x the pairs/s at K = 4); batch_size still counts "
                                   "pairs. No effect on data where no response recurs")
    padding_side: Literal["left", "right"] = option("right", "padding side of training batches (scores do not "
                                                    "depend on it: position ids come from the attention mask)")
    eval_batch_size: int = option(64, "pairs per evaluation batch per process")
    max_eval_pairs: int = option(0, "evaluate on at most this many held-out pairs (0 = all)")

    def __post_init__(self) -> None:
        super().__post_init__()
        check(bool(str(self.model).strip()), "model must not be empty")
        check_positive(self, "max_length", "eval_batch_size")
        check_positive(self, "max_eval_pairs", "center_coef", allow_zero=True)
        check(self.max_length >= 2, f"max_length must be >= 2, got {self.max_length}")
        check(math.isfinite(self.margin), f"margin must be finite, got {self.margin!r}")


# ----------------------------------------------------------------------------- loss and evaluation
def runs_shared_prompt(model: torch.nn.Module, width: int) -> bool:
    """Whether :func:`pair_rewards` runs ``model`` on the one-row layout of a pair batch ``width`` tokens wide."""
    head = getattr(core_model(model), "score", None)  # transformers' sequence-classification head
    return isinstance(head, torch.nn.Module) and supports_shared_prompt(model, width)


def pair_rewards(model: torch.nn.Module, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """``(chosen_rewards, rejected_rewards)``, ``[B]`` each, from ONE forward: one row per pair with the prompt
    computed once (:func:`rlhf.sequence.shared_prompt_layout`; the scalar head read at each response's last
    token) when the model supports it, else the stacked ``[2B, T]`` batch. The same numbers either way
    (tests/rlhf/test_speed_equivalence.py)."""
    layout = shared_prompt_layout(batch)
    if layout is not None and runs_shared_prompt(model, layout["input_ids"].shape[1]):
        return _shared_prompt_rewards(model, core_model(model).score, layout)
    both = concat_pairs(batch)
    rewards = reward_scores(model, both["input_ids"], both["attention_mask"])
    chosen, rejected = rewards.chunk(2)
    return chosen, rejected


def _shared_prompt_rewards(model: torch.nn.Module, head: torch.nn.Module, layout: dict[str, torch.Tensor]
                           ) -> tuple[torch.Tensor, torch.Tensor]:
    last = torch.stack([layout["chosen_last"], layout["rejected_last"]], 1)  # [B, 2]
    lean = classifier_scores(model, layout["input_ids"], layout["attention_mask"], layout["position_ids"], last)
    if lean is not None:  # the lean forward: the head at the two read positions only
        chosen, rejected = lean[..., 0].float().unbind(1)
        return chosen, rejected
    # The model pools its score at the row's last token only; the head's per-position output [B, W, 1] (read by
    # a forward hook, so DDP's forward still runs) has both responses' last tokens.
    captured: list[torch.Tensor] = []
    handle = head.register_forward_hook(lambda module, args, out: captured.append(out))
    try:
        model(input_ids=layout["input_ids"], attention_mask=layout["attention_mask"],
              position_ids=layout["position_ids"], use_cache=False)
    finally:
        handle.remove()
    per_position = captured[-1][..., 0].float()  # [B, W]
    return (per_position.gather(1, layout["chosen_last"][:, None]).squeeze(1),
            per_position.gather(1, layout["rejected_last"][:, None]).squeeze(1))


def _margin(batch: dict[str, torch.Tensor], default: float) -> torch.Tensor | float | None:
    if "margin" in batch:
        return batch["margin"]
    return default or None


def reward_loss(model: torch.nn.Module, batch: dict[str, torch.Tensor], *, margin: float = 0.0,
                center_coef: float = 0.0) -> tuple[torch.Tensor, dict[str, float]]:
    """The Bradley-Terry loss of a micro-batch and its stats as ``train/...`` metrics (plus the token count);
    ``margin`` (unless the batch has its own) and ``center_coef`` are :func:`rl_core.preference.bradley_terry_loss`'s."""
    chosen, rejected = pair_values(*pair_rewards(model, batch), batch)
    loss, stats = bradley_terry_loss(chosen, rejected, margin=_margin(batch, margin), center_coef=center_coef)
    out = {f"train/{k}": v for k, v in stats.items() if k != "loss"}  # the engine logs train/loss itself
    out[TOKENS_KEY] = float(batch["chosen_attention_mask"].sum() + batch["rejected_attention_mask"].sum())
    return loss, out


def reward_eval_sums(model: torch.nn.Module, batch: dict[str, torch.Tensor], margin: float = 0.0
                     ) -> dict[str, torch.Tensor]:
    """Per-pair sums for held-out metrics (``[B]`` each): BT loss, correct, margin, reward sum and square; with
    the annotators' ``p_chosen``: the ceiling max(p, 1 - p) and the expected correctness of the model's pick."""
    chosen, rejected = pair_values(*pair_rewards(model, batch), batch)
    m = _margin(batch, margin)
    diff = chosen - rejected
    nll = -torch.nn.functional.logsigmoid(diff - (m if m is not None else 0.0))
    sums = {"pairs": torch.ones_like(diff), "nll": nll, "correct": (diff > 0).float(), "margin": diff,
            "reward": chosen + rejected, "reward_sq": chosen ** 2 + rejected ** 2}
    if "p_chosen" in batch:
        p = batch["p_chosen"].to(diff.dtype)
        sums["bayes"] = torch.maximum(p, 1.0 - p)
        # P(the model's pick is the label an annotator draws): the label noise integrated out
        sums["expected_correct"] = torch.where(diff > 0, p, 1.0 - p)
    return sums


def eval_metrics(totals: dict[str, float]) -> dict[str, float]:
    """``eval/loss``, ``eval/accuracy``, ``eval/margin``, ``eval/mean_reward``, ``eval/reward_std`` (and
    ``eval/bayes_accuracy``, ``eval/expected_accuracy`` when the pairs carry ``p_chosen``)."""
    n = max(totals["pairs"], 1.0)
    mean = totals["reward"] / (2 * n)
    var = max(totals["reward_sq"] / (2 * n) - mean ** 2, 0.0)
    out = {"eval/loss": totals["nll"] / n, "eval/accuracy": totals["correct"] / n, "eval/margin": totals["margin"] / n,
           "eval/mean_reward": mean, "eval/reward_std": math.sqrt(var), "eval/pairs": totals["pairs"]}
    if "bayes" in totals:
        out["eval/bayes_accuracy"] = totals["bayes"] / n
        out["eval/expected_accuracy"] = totals["expected_correct"] / n
    return out


def load_gold_eval(source: str, tokenizer: Any, max_length: int, skip_invalid: bool = False
                   ) -> tuple[list[list[int]], dict[str, list[float]]]:
    """Encoded ``prompt + response`` sequences of ``{prompt, response, score}`` rows and their targets:
    ``{"gold": scores}``, plus ``"utility"`` when every row carries the annotators' ``utility`` (``rlhf
    preferences`` writes it when its annotators compare another utility than the gold score)."""
    rows = load_rows(source, fields={"prompt": "text_or_messages", "response": "any", "score": "float"},
                     optional={"utility": "float"}, skip_invalid=skip_invalid)
    seqs = []
    for row in rows.rows:
        if not isinstance(row["response"], (str, list)):
            raise UserError(f"{source}: field 'response' must be a string or a message list")
        p, r = encode_prompt_response(tokenizer, row["prompt"], row["response"])
        p, (r,) = fit_to_length(p, [r], max_length)
        seqs.append(p + r)
    targets = {"gold": [float(row["score"]) for row in rows.rows]}
    if rows.rows and all(row.get("utility") is not None for row in rows.rows):
        targets["utility"] = [float(row["utility"]) for row in rows.rows]
    return seqs, targets


def target_pearsons(model: torch.nn.Module, tokenizer: Any, seqs: list[list[int]], targets: dict[str, list[float]],
                    batch_size: int) -> dict[str, float]:
    """``{"<target>_pearson": r}``: the Pearson correlation of the model's rewards on ``seqs`` with each target
    (model mode restored)."""
    was_training = model.training
    model.eval()
    try:
        scores = score_sequences(model, seqs, pad_token_id=tokenizer.pad_token_id, batch_size=batch_size)
    finally:
        model.train(was_training)
    return {f"{name}_pearson": pearson(scores, values) for name, values in targets.items()}


# ----------------------------------------------------------------------------- the phases of train_reward
def load_model(cfg: RewardConfig, out_dir: Path | None = None, write: bool = True, sharded: bool = False
               ) -> tuple[Any, torch.nn.Module]:
    """``(tokenizer, model)``: the tokenizer (pad != EOS) and the LM's transformer with a new scalar head read at
    the last real token (or a reward model to continue training)."""
    tokenizer = load_tokenizer(cfg.model, padding_side=cfg.padding_side)
    model = load_reward_model(cfg.model, tokenizer)
    model = starting_model(model, cfg.model, cfg.peft, Path(out_dir or cfg.output_dir) / BASE_MODEL_DIR, tokenizer,
                           write=write)
    # (with LoRA the new score head is trained in full and saved in the adapter: PEFT's SEQ_CLS modules_to_save)
    model = prepare_for_training(model, cfg.peft, gradient_checkpointing=cfg.gradient_checkpointing,
                                 task_type="SEQ_CLS", base_dtype=base_dtype(cfg.peft, cfg.precision, sharded))
    return tokenizer, model


def load_data(cfg: RewardConfig, tokenizer: Any) -> tuple[list[dict[str, Any]], list[dict[str, Any]] | None,
                                                         PreferenceStats, PreferenceStats | None,
                                                         list[list[int]], dict[str, list[float]]]:
    """``(train_set, eval_set, train_stats, eval_stats, gold_seqs, gold)``: validated pairs tokenised as prompt
    ids + response ids + EOS and truncated explicitly (held-out pairs keep the annotators' ``p_chosen``), and the
    encoded gold-eval samples with their targets (:func:`load_gold_eval`; empty without ``gold_eval_data``)."""
    data_kw = dict(max_length=cfg.max_length, truncation=cfg.truncation, skip_invalid=cfg.skip_invalid)
    train_set, train_stats = build_preference_dataset(cfg.train_data, tokenizer, split=cfg.train_split, **data_kw)
    eval_set, eval_stats = None, None
    eval_data = paired_default(cfg, "eval_data", "train_data")  # the task's held-out file only with its train file
    if eval_data:
        eval_rows = load_preference_rows(eval_data, split=cfg.eval_split, skip_invalid=cfg.skip_invalid,
                                         keep={"p_chosen": "float"})
        if cfg.max_eval_pairs:
            n = cfg.max_eval_pairs
            eval_rows.pairs, eval_rows.where = eval_rows.pairs[:n], eval_rows.where[:n]
        eval_set, eval_stats = build_preference_dataset(eval_rows, tokenizer, **data_kw)
    gold_seqs, gold = (load_gold_eval(cfg.gold_eval_data, tokenizer, cfg.max_length, cfg.skip_invalid)
                       if cfg.gold_eval_data else ([], {}))
    if cfg.gold_eval_data and len(gold_seqs) < 3:
        raise DataError(f"{cfg.gold_eval_data}: need at least 3 rows for a correlation, got {len(gold_seqs)}")
    return train_set, eval_set, train_stats, eval_stats, gold_seqs, gold


def evaluate_model(run: Run, model: torch.nn.Module, tokenizer: Any, eval_dl: Any, cfg: RewardConfig,
                   gold_seqs: list[list[int]], gold: dict[str, list[float]]) -> dict[str, float]:
    """Held-out pair metrics (:func:`eval_metrics`) and, on the main process, ``eval/gold_pearson`` (and
    ``eval/utility_pearson`` where the gold-eval rows carry the annotators' utility)."""
    out = {}
    if eval_dl is not None:
        out = eval_metrics(run.evaluate(model, eval_dl, lambda m, b: reward_eval_sums(m, b, cfg.margin)))
    if gold:
        # FSDP: gathered, so the main process can score alone. Under the run's autocast, as training: the lean
        # forward then runs a --precision bf16 model (outside autocast its mixed-precision-patched forward is
        # transformers', which casts inside)
        with run.full_weights(model), run.accelerator.autocast():
            if run.is_main:
                out |= {f"eval/{k}": v for k, v in target_pearsons(run.unwrap(model), tokenizer, gold_seqs, gold,
                                                                   cfg.eval_batch_size).items()}
    return out


def summarize(run: Run, model: torch.nn.Module, initial: dict[str, float], final: dict[str, float],
              train_stats: PreferenceStats, eval_stats: PreferenceStats | None,
              pairs_per_second: float | None) -> dict[str, Any]:
    """The stage's part of summary.json: training and held-out figures, before (``initial_eval_*``) and after."""
    summary: dict[str, Any] = {
        "num_parameters": count_parameters(run.unwrap(model)),
        "train_loss": run.last_train_metrics.get("train/loss"),
        "train_accuracy": run.last_train_metrics.get("train/accuracy"),
        "train_pairs_per_second": pairs_per_second,
        "data": {"train": train_stats.as_dict(), "eval": eval_stats.as_dict() if eval_stats else None},
    }
    for key in ("loss", "accuracy", "expected_accuracy", "bayes_accuracy", "margin", "mean_reward", "reward_std",
                "gold_pearson", "utility_pearson"):
        if f"eval/{key}" in final:
            summary[f"eval_{key}"] = final[f"eval/{key}"]
            if f"eval/{key}" in initial:
                summary[f"initial_eval_{key}"] = initial[f"eval/{key}"]
    return summary


# ----------------------------------------------------------------------------- the stage
def train_reward(cfg: RewardConfig, resume: bool = False) -> dict[str, Any]:
    """Train a reward model on ``cfg.train_data``; returns the summary (also in summary.json)."""
    # 1. run context: accelerator, seeds, output dir, the checkpoint to resume from (if any)
    run = start_run(cfg, stage="reward", resume=resume)
    if cfg.gold_eval_data:
        run.require_full_weights("gold_eval_data (scored on the main process; set it null)", gathered=True)

    # 2. tokenizer and model: the LM's transformer with a new scalar head read at the last real token
    tokenizer, model = load_model(cfg, run.out, write=run.is_main, sharded=run.sharded)
    run.print(f"reward: {count_parameters(model):,} parameters, initialised from {cfg.model}")

    # 3. data: validated pairs, tokenised (prompt ids + response ids + EOS), truncated explicitly (to the model's
    #    positions where max_length is longer); gold-eval rows
    cfg = fit_max_length(cfg, model, tokenizer)
    train_set, eval_set, train_stats, eval_stats, gold_seqs, gold = load_data(cfg, tokenizer)
    collate = PreferenceCollator(tokenizer.pad_token_id, padding_side=cfg.padding_side)
    # group_by_length: megabatches of 8 batches sorted by the width of the layout the forward runs, then the
    # batches shuffled (rlhf.engine.EpochSampler)
    widths = pair_widths(train_set, functools.partial(runs_shared_prompt, model))
    train_dl, count_fn = pair_loader(run, train_set, widths, collate, group_responses=cfg.group_responses,
                                     length_order="shuffled_batches")
    # held-out pairs in their order, each batch's distinct responses run once (the pairs of a prompt are
    # consecutive in files of all pairs of K responses: the same sums from a third of the rows at K = 4)
    eval_dl = (run.dataloader(eval_set, ResponseCoverCollator(collate, grouped=False), batch_size=cfg.eval_batch_size)
               if eval_set else None)

    # 4. optimiser and schedule, accelerate preparation, then --resume restores weights/optimiser/RNG/position
    model, optimizer, train_dl, eval_dl, scheduler = run.setup_training(model, train_dl, eval_dl)

    def evaluate() -> dict[str, float]:
        return evaluate_model(run, model, tokenizer, eval_dl, cfg, gold_seqs, gold)

    # 5. the starting model on held-out pairs (step 0: an untrained head ranks at chance) and the data counts
    initial = run.initial_evaluation(evaluate, data_metrics(train_stats, "pairs"))

    # 6. train: one forward over [chosen; rejected] per micro-batch, BT loss, clip + guard + step, log, eval, save
    pairs_seen, t_start, t_other = 0, time.perf_counter(), 0.0  # throughput excludes evaluation and saving
    for micro_batches in run.train_steps(train_dl):
        stats = accumulate_pairs(
            run, model, micro_batches,
            lambda batch: reward_loss(model, batch, margin=cfg.margin, center_coef=cfg.center_coef), count_fn)
        stats |= run.optimizer_step(model, optimizer, scheduler)
        pairs_seen += sum(batch_pairs(b) for b in micro_batches)
        run.track(stats)
        t = time.perf_counter()
        if run.due(cfg.eval_every):
            run.log(evaluate())
        if run.due(cfg.save_every):
            run.save_checkpoint()
        t_other += time.perf_counter() - t
    t_train = time.perf_counter() - t_start - t_other

    # 7. the stage epilogue (final checkpoint, held-out evaluation), the plain HF directory
    #    (AutoModelForSequenceClassification) and summary.json
    final = run.final_evaluation(evaluate)
    pairs_seen = run.total_over_processes(pairs_seen)  # whole groups: the processes' shares are unequal
    pairs_per_second = pairs_seen / t_train if t_train > 0 else None
    return run.finish(model, tokenizer, summarize(run, model, initial, final, train_stats, eval_stats, pairs_per_second))
