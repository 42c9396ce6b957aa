"""``rlhf dpo``: Direct Preference Optimization on preference pairs (Rafailov et al. 2023, eq. 7).

The policy starts from ``model`` (the SFT model); the reference is the frozen starting model. Each pair's
``log pi(y|x)`` is the sum of the response-token log-probs (EOS included) from
:func:`rlhf.sequence.summed_logprobs`, the one shift and mask; the loss is
:func:`rl_core.preference.dpo_loss` (``loss_type``: ``sigmoid``, ``ipo``, ``cdpo``, ``hinge``, TRL 1.20's
definitions; ``cdpo`` is the sigmoid loss with ``label_smoothing``). Two reference-free kinds need no reference
model at all, so none is loaded and no reference pass runs: ``orpo`` (Hong et al. 2024,
:func:`rl_core.preference.orpo_loss`: the chosen responses' NLL plus ``beta`` times the odds-ratio term; ``beta``
plays ORPO's lambda) and ``simpo`` (Meng et al. 2024, :func:`rl_core.preference.simpo_loss`: the margin of
length-averaged log-probs with target margin ``simpo_gamma``; SimPO's own beta is around 2). Their
``rewards/*`` stats are the policy's own implicit rewards (``beta`` times the averaged log-probs, as TRL's).

Reference log-probs. By default (``precompute_ref: true``) they are computed ONCE, in a no-grad pass before
training over the held-out pairs and the training pairs the run will draw (all of them, or, when ``max_steps``
ends the run inside the first epoch, the prefix of the epoch-0 order it consumes), batched by length, stored
with the examples, and the reference model is freed, so a step costs one forward and backward of the policy.
When the reference would be the very weights the policy starts from, in the policy's dtype (``ref_dtype: fp32``,
no LoRA), no reference model is loaded at all: the policy computes the reference log-probs
itself before its first update (eval mode, no gradients), one model load and one model copy less
(:func:`policy_is_reference`; a resumed run does the same, as its weights are restored only after this pass).
``precompute_ref: false`` keeps the reference model in memory and runs it on every batch instead (the same
numbers, up to float noise). Either way chosen and rejected go through ONE concatenated ``[2B, T]`` forward per
batch (:func:`rlhf.pairs.concat_pairs`).

Batches. ``group_by_length: true`` (default) draws batches of pairs of similar length (transformers'
``get_length_grouped_indices``, seeded by ``(seed, epoch)``), which removes most padding; ``false`` is the
engine's plain shuffle.

Metrics (TRL's names). Training, every ``log_every`` steps: ``train/loss`` (the engine's name for the loss),
``rewards/chosen``, ``rewards/rejected``, ``rewards/margins``, ``rewards/accuracies``, ``logps/chosen``,
``logps/rejected`` (implicit rewards ``beta * (log pi - log ref)``; means over pairs), plus the engine's
``train/grad_norm``, ``train/learning_rate``, ``train/tokens_per_second``. Held-out pairs, at step 0 (the
starting model: ``eval/loss`` is ln 2 for ``sigmoid``), every ``eval_every`` steps and at the end: the same
names under ``eval/`` (``eval/loss``, ``eval/rewards/accuracies``, ...), means over every held-out pair.

Output directory (besides ``config.yaml``, ``metrics.jsonl``, ``summary.json`` of :mod:`rlhf.engine`)::

    output_dir/                          the final policy as a plain HF directory (safetensors, config, tokenizer)
    output_dir/models/step-NNNNNNN/      the policy every save_every steps and at the last step (save_models),
                                         plain HF dirs for `rlhf evaluate` (gold score vs KL through training);
                                         step 0 is ``model`` itself. summary.json["models"] maps step -> dir.
    output_dir/checkpoints/step-NNNNNNN/ accelerate state for --resume (latest keep_checkpoints kept)

This is the layout of ``rlhf ppo`` too. A resumed run recomputes the reference log-probs from ``model`` (the
starting model, not the resumed policy), then restores weights, optimiser, scheduler, RNG and data position.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import contextlib
import copy
import functools
import time

import torch

from rl_core.infra.config import ConfigError, check, check_positive, option, paired_default
from rl_core.preference import dpo_loss, orpo_loss, simpo_loss
from rlhf.adapters import BASE_MODEL_DIR, AdapterDisabled, base_dtype, prepare_for_training, starting_model
from rlhf.data import Truncation
from rlhf.engine import TOKENS_KEY, Run, TrainConfig, data_metrics, start_run
from rlhf.models import (FROZEN_DTYPE_HELP, FrozenDtype, count_parameters, disable_dropout, fit_max_length,
                         load_causal_lm, load_frozen_lm, load_tokenizer, save_model_atomic)
from rlhf.pairs import (GROUP_FIELD, PairSelection, PreferenceCollator, PreferenceStats, ResponseCoverCollator,
                         accumulate_pairs, batch_pairs, build_preference_dataset, concat_pairs, load_preference_rows,
                         pair_loader, pair_values, pair_widths, response_cover, select_pairs, width_order)
from rlhf.sequence import accepts_logits_to_keep, shared_prompt_layout, shared_prompt_logprobs, summed_logprobs
from rlhf.sequence import supports_shared_prompt

# the precomputed reference log-probs a pair carries (DPOCollator)
REF_KEYS = ("ref_chosen_logps", "ref_rejected_logps")
LossType = Literal["sigmoid", "ipo", "cdpo", "hinge", "orpo", "simpo"]
# Losses with no reference model: the policy's own likelihood is the implicit reward (ORPO, SimPO).
REFERENCE_FREE = ("orpo", "simpo")
MODELS_DIR = "models"
STAT_NAMES = ("rewards/chosen", "rewards/rejected", "rewards/margins", "rewards/accuracies", "logps/chosen",
              "logps/rejected")


# ----------------------------------------------------------------------------- config
@dataclass
class DPOConfig(TrainConfig):
    """``rlhf dpo``: Direct Preference Optimization of a causal LM on preference pairs."""

    output_dir: str = option("runs/sentiment/dpo", "directory for checkpoints, metrics, models and summary.json")
    model: str = option("runs/sentiment/sft", "policy initialisation and frozen reference: a local directory or hub id")
    train_data: str = option("runs/sentiment/preferences/train.jsonl", "preference pairs ({prompt, chosen, rejected} "
                             "rows; any rlhf.data source)")
    eval_data: str | None = option("runs/sentiment/preferences/test.jsonl", "held-out preference pairs; null = none")
    train_split: str = option("train", "split of train_data (save_to_disk DatasetDicts and hub data sets)")
    eval_split: str = option("test", "split of eval_data")
    max_length: int = option(128, "maximum tokens per sequence (prompt + response + EOS)")
    truncation: Truncation = option("truncate", "over-long pairs: error, drop, or truncate (prompt from the left, "
                                    "then the responses' tails)")
    pair_selection: PairSelection = option("all", "all: train on every pair; best_vs_worst: where the data labels "
                                           "several pairs of each prompt's responses, one pair per prompt, the "
                                           "response that won the largest share of its comparisons over the one "
                                           "that won the smallest (grouped by a prompt_id column, else the prompt)")
    beta: float = option(0.1, "DPO inverse temperature (IPO: the regulariser tau); higher stays closer to the reference")
    loss_type: LossType = option("sigmoid", "sigmoid (DPO), ipo (length-averaged, as TRL), cdpo (conservative DPO: "
                                 "sigmoid with label_smoothing), hinge (SLiC); reference-free: orpo (NLL + beta * "
                                 "odds-ratio term, beta = ORPO's lambda), simpo (length-normalised margin with "
                                 "simpo_gamma; try beta 2)")
    simpo_gamma: float = option(0.5, "simpo: target reward margin gamma (Meng et al. 2024)")
    label_smoothing: float = option(0.0, "cdpo: probability that a preference label is flipped, in [0, 0.5)")
    sft_weight: float = option(0.0, "add this times the chosen responses' token-mean NLL to the loss (RPO, Pang et "
                               "al. 2024; TRL's loss_type [sigmoid, sft] with loss_weights [1, w]): keeps the "
                               "chosen responses likely; DPO-family loss types only")
    precompute_ref: bool = option(True, "compute the reference log-probs once before training and free the reference "
                                  "model (false: keep it in memory and run it on every batch)")
    ref_batch_size: int = option(64, "pairs per forward in the reference precompute pass")
    ref_dtype: FrozenDtype = option("fp32", FROZEN_DTYPE_HELP)
    group_by_length: bool = option(True, "batch pairs of similar length together (transformers' group_by_length: "
                                   "megabatches of 50 batches sorted by length), so batches carry little padding")
    group_responses: bool = option(True, "where responses recur across pairs (pair_selection all on all pairs of K "
                                   "responses per prompt), batch the pairs that share them together and run each "
                                   "distinct response once per batch (the same per-pair losses, about half the "
                                   "forward at K = 4); batch_size still counts pairs. No effect where no response "
                                   "recurs (best_vs_worst)")
    eval_batch_size: int = option(64, "pairs per evaluation batch per process")
    max_eval_pairs: int = option(0, "evaluate on at most this many held-out pairs (0 = all)")
    save_models: bool = option(True, "save the policy as an HF directory in models/step-NNNNNNN every save_every steps "
                               "and at the end")
    disable_dropout: bool = option(True, "set every dropout probability of the policy and reference to 0 (as TRL), so "
                                   "policy == reference at step 0")
    lr: float = option(5e-5, "peak learning rate (AdamW)")
    batch_size: int = option(32, "pairs per micro-batch per process")
    lr_scheduler: str = option("linear", "transformers.get_scheduler name: linear, cosine, constant, ...")
    warmup_ratio: float = option(0.1, "fraction of the steps spent warming the learning rate up from 0")
    log_every: int = option(5, "log training metrics every N steps")

    def __post_init__(self) -> None:
        super().__post_init__()
        check_positive(self, "max_length", "ref_batch_size", "eval_batch_size")
        check_positive(self, "max_eval_pairs", allow_zero=True)
        check(self.max_length >= 2, f"max_length must be >= 2, got {self.max_length}")
        # beta, loss_type and label_smoothing have ONE set of rules, the loss's own: ask it, on one dummy pair
        zero, one = torch.zeros(1), torch.ones(1)
        if self.loss_type == "orpo":
            check(self.label_smoothing == 0.0, "label_smoothing does not apply to loss_type orpo")
        try:
            pair_loss({"chosen_logps": -one, "rejected_logps": -one, "chosen_lengths": one, "rejected_lengths": one},
                      zero, zero, beta=self.beta, loss_type=self.loss_type, label_smoothing=self.label_smoothing,
                      simpo_gamma=self.simpo_gamma, sft_weight=self.sft_weight)
        except ValueError as e:  # the loss names its loss_type argument `kind`
            raise ConfigError(str(e).replace("kind='", "loss_type '").replace("kind=", "loss_type ")) from None


# ----------------------------------------------------------------------------- log-probs of a batch of pairs
def runs_shared_prompt(model: torch.nn.Module, width: int) -> bool:
    """Whether :func:`pair_logps` runs ``model`` on the one-row layout of a pair batch ``width`` tokens wide."""
    return accepts_logits_to_keep(model) and supports_shared_prompt(model, width)


def pair_logps(model: torch.nn.Module, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Summed response log-probs of both sides of each pair with ONE forward: ``chosen_logps``,
    ``rejected_logps`` ``[B]``, and the response lengths in tokens ``chosen_lengths``, ``rejected_lengths``
    ``[B]`` (IPO's normaliser). ``batch`` is a :class:`rlhf.pairs.PreferenceCollator` batch.

    The forward is one row per pair with the prompt computed once (:func:`rlhf.sequence.shared_prompt_layout`)
    when the model runs it (:func:`runs_shared_prompt`), else one ``[2B, T]`` batch of
    both sides; the numbers are the same (tests/rlhf/test_speed_equivalence.py).
    """
    seq = concat_pairs(batch)  # [2B, T], chosen rows first
    layout = shared_prompt_layout(batch)
    if layout is not None and runs_shared_prompt(model, layout["input_ids"].shape[1]):
        chosen, rejected = shared_prompt_logprobs(model, layout)
    else:
        chosen, rejected = summed_logprobs(model, seq["input_ids"], seq["attention_mask"],
                                           seq["response_mask"]).chunk(2)
    # response tokens per row (TRL's IPO normaliser: the unshifted completion mask)
    chosen_lengths, rejected_lengths = (seq["response_mask"] * seq["attention_mask"]).sum(-1).to(chosen.dtype).chunk(2)
    return {"chosen_logps": chosen, "rejected_logps": rejected,
            "chosen_lengths": chosen_lengths, "rejected_lengths": rejected_lengths}


def per_pair_logps(lp: dict[str, torch.Tensor], batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """:func:`pair_logps` of a batch's rows as each pair's (:func:`rlhf.pairs.pair_values`: a batch of grouped
    pairs runs each distinct response once)."""
    out: dict[str, torch.Tensor] = {}
    for value in ("logps", "lengths"):
        out[f"chosen_{value}"], out[f"rejected_{value}"] = pair_values(lp[f"chosen_{value}"], lp[f"rejected_{value}"],
                                                                       batch)
    return out


def pair_loss(lp: dict[str, torch.Tensor], ref_chosen: torch.Tensor | None, ref_rejected: torch.Tensor | None, *,
              beta: float, loss_type: LossType, label_smoothing: float = 0.0, simpo_gamma: float = 0.5,
              sft_weight: float = 0.0) -> tuple[torch.Tensor, dict[str, float]]:
    """The loss of ``loss_type`` on pair log-probs ``lp`` (:func:`pair_logps`): the DPO family
    (:func:`rl_core.preference.dpo_loss`) against the reference log-probs, or, reference-free, ORPO
    (:func:`rl_core.preference.orpo_loss`, ``beta`` = its lambda) or SimPO
    (:func:`rl_core.preference.simpo_loss`, ``beta`` and ``simpo_gamma``), which ignore ``ref_*``.
    ``sft_weight``: the DPO family's RPO term (:func:`rl_core.preference.dpo_loss`)."""
    lengths = {"chosen_lengths": lp["chosen_lengths"], "rejected_lengths": lp["rejected_lengths"]}
    if sft_weight and loss_type in REFERENCE_FREE:
        raise ValueError(f"sft_weight applies to the DPO-family loss types; {loss_type} has its own NLL settings")
    if loss_type == "orpo":
        return orpo_loss(lp["chosen_logps"], lp["rejected_logps"], *lengths.values(), beta)
    if loss_type == "simpo":
        return simpo_loss(lp["chosen_logps"], lp["rejected_logps"], *lengths.values(), beta, simpo_gamma,
                          label_smoothing)
    return dpo_loss(lp["chosen_logps"], lp["rejected_logps"], ref_chosen, ref_rejected, beta, loss_type,
                    label_smoothing, **lengths, sft_weight=sft_weight)


def dpo_batch_loss(policy: torch.nn.Module, batch: dict[str, torch.Tensor], *, beta: float, loss_type: LossType,
                   label_smoothing: float = 0.0, reference: torch.nn.Module | None = None, simpo_gamma: float = 0.5,
                   sft_weight: float = 0.0) -> tuple[torch.Tensor, dict[str, float], dict[str, torch.Tensor]]:
    """DPO loss of one collated batch: ``(loss, stats, logps)``.

    The policy runs one concatenated forward (:func:`pair_logps`); the reference log-probs come from
    ``reference`` (a live model, run without gradients) or, when it is None, from the batch's stored
    ``ref_chosen_logps`` / ``ref_rejected_logps`` (:class:`DPOCollator`). ``logps`` holds the ``[B]`` tensors
    the loss was computed from (policy, reference and lengths). ``beta``, ``loss_type``, ``label_smoothing``:
    :func:`rl_core.preference.dpo_loss`'s.
    """
    lp = per_pair_logps(pair_logps(policy, batch), batch)
    if loss_type in REFERENCE_FREE:
        ref_chosen = ref_rejected = torch.zeros_like(lp["chosen_logps"])  # unused: no reference model
    elif reference is None:
        if "ref_chosen_logps" not in batch:
            raise RuntimeError("dpo: no reference model and no precomputed reference log-probs in this batch")
        ref_chosen, ref_rejected = batch["ref_chosen_logps"], batch["ref_rejected_logps"]
    else:
        with torch.no_grad():
            ref = per_pair_logps(pair_logps(reference, batch), batch)
        ref_chosen, ref_rejected = ref["chosen_logps"], ref["rejected_logps"]
    loss, stats = pair_loss(lp, ref_chosen, ref_rejected, beta=beta, loss_type=loss_type,
                            label_smoothing=label_smoothing, simpo_gamma=simpo_gamma, sft_weight=sft_weight)
    return loss, stats, {**lp, "ref_chosen_logps": ref_chosen, "ref_rejected_logps": ref_rejected}


@torch.inference_mode()
def reference_logps(reference: torch.nn.Module, examples: list[dict[str, Any]], collate: Any, *, batch_size: int,
                    device: Any, autocast: Any = None) -> list[tuple[float, float]]:
    """``(ref_chosen_logps, ref_rejected_logps)`` of every tokenised pair, in the order given (the precompute pass).

    A response's log-probs under a fixed model depend on its prompt and itself alone, so where responses recur
    across pairs (all pairs of K responses per prompt: each response is in K-1 of them) the pass runs each
    distinct prompt + response once, two to a row (:func:`rlhf.pairs.response_cover`): a third of the rows for
    the demo's pairs of 4 responses per prompt. Where none recurs it runs the pairs as given. Rows are batched in
    order of their width in the layout the forward runs (:func:`rlhf.pairs.width_order`; the result does not
    depend on the batching, to float rounding: position ids come from the attention mask), so batches carry
    almost no padding; the results are put back in the original order.
    """
    was_training = getattr(reference, "training", False)  # the policy as its own reference: back to train mode
    reference.eval()
    cover, where = response_cover(examples)
    rows = cover if len(cover) < len(examples) else examples
    order = width_order(rows, functools.partial(runs_shared_prompt, reference))
    out: list[tuple[float, float]] = [(0.0, 0.0)] * len(rows)
    for start in range(0, len(order), batch_size):
        idx = order[start:start + batch_size]
        batch = {k: v.to(device) for k, v in collate([rows[i] for i in idx]).items()}
        with autocast() if autocast is not None else contextlib.nullcontext():
            lp = pair_logps(reference, batch)
        for i, rc, rr in zip(idx, lp["chosen_logps"].float().tolist(), lp["rejected_logps"].float().tolist()):
            out[i] = (rc, rr)
    if was_training:
        reference.train()
    return out if rows is examples else [(out[c][side_c], out[r][side_r]) for (c, side_c), (r, side_r) in where]


@dataclass
class DPOCollator:
    """:class:`rlhf.pairs.PreferenceCollator` plus the stored reference log-probs ``ref_chosen_logps``,
    ``ref_rejected_logps`` ``[B]`` when the examples carry them (``precompute_ref``)."""

    pairs: Any  # a PreferenceCollator

    def __call__(self, examples: list[dict[str, Any]]) -> dict[str, torch.Tensor]:
        out = self.pairs(examples)
        has_ref = ["ref_chosen_logps" in ex for ex in examples]
        if any(has_ref) and not all(has_ref):  # a pair outside the precomputed prefix of the run's order
            raise RuntimeError("dpo: a batch mixes pairs with and without precomputed reference log-probs")
        if has_ref and all(has_ref):
            for key in REF_KEYS:
                out[key] = torch.tensor([ex[key] for ex in examples], dtype=torch.float32)
        return out


# ----------------------------------------------------------------------------- the phases of train_dpo
def policy_is_reference(cfg: DPOConfig) -> bool:
    """True when the policy itself, before its first update, IS the reference: the reference log-probs are
    precomputed (``precompute_ref``), the reference would be the same starting weights in the same dtype (fp32,
    as the policy is loaded; ``ref_dtype: fp32``), not LoRA (whose reference is the adapter-disabled policy) and
    not reference-free. Then no reference model is loaded: the policy computes the reference log-probs in eval
    mode without gradients (under the run's autocast, as a loaded reference), with the same numbers
    (tests/rlhf/test_dpo.py)."""
    return cfg.precompute_ref and cfg.ref_dtype == "fp32" and not cfg.peft.enabled and cfg.loss_type not in REFERENCE_FREE


def pre_pass_view(policy: torch.nn.Module, device: Any) -> torch.nn.Module:
    """The policy for a pass before accelerate's ``prepare`` (the reference pre-pass), on ``device``: a shallow
    copy, i.e. the policy's very parameters and submodules in a module object of its own. Why: rlhf.fast_forward
    picks a forward once per model object, and ``prepare`` may still change the policy in place (FSDP2's
    ``fully_shard`` hooks, mixed precision's patched forward), so the choice made for the pre-pass must not stick
    to the policy (with the policy itself, FSDP2 DPO failed and bf16 training took another forward). ``prepare``
    would move the policy to the device anyway."""
    return copy.copy(policy.to(device))


def load_models(cfg: DPOConfig, device: Any, load_reference: bool = True
                ) -> tuple[Any, torch.nn.Module, torch.nn.Module | None]:
    """``(tokenizer, policy, reference)``: the tokenizer (pad != EOS, right padding), the policy and the same
    starting model frozen as the reference (on ``device``; None for a reference-free ``loss_type``, which never
    loads it, and with ``load_reference`` false: :func:`policy_is_reference`); dropout off in both when
    ``disable_dropout``."""
    tokenizer = load_tokenizer(cfg.model, padding_side="right")
    policy = load_causal_lm(cfg.model, tokenizer)
    reference = None
    # LoRA: the reference is the adapter off
    if load_reference and cfg.loss_type not in REFERENCE_FREE and not cfg.peft.enabled:
        reference = load_frozen_lm(cfg.model, tokenizer, cfg.ref_dtype, device)
    if cfg.disable_dropout:
        disable_dropout(policy)
        if reference is not None:
            disable_dropout(reference)
    return tokenizer, policy, reference


def load_pairs(cfg: DPOConfig, tokenizer: Any, verbose: bool
               ) -> tuple[list[dict[str, Any]], list[dict[str, Any]] | None, PreferenceStats, PreferenceStats | None]:
    """``(train_set, eval_set, train_stats, eval_stats)``: validated pairs tokenised as prompt ids + response ids
    + EOS, truncated explicitly (``eval_set`` None without ``eval_data``; at most ``max_eval_pairs``)."""
    data_kw = dict(max_length=cfg.max_length, truncation=cfg.truncation, skip_invalid=cfg.skip_invalid, verbose=verbose)
    train_rows = load_preference_rows(cfg.train_data, split=cfg.train_split, skip_invalid=cfg.skip_invalid,
                                      keep={GROUP_FIELD: "any"})
    train_rows = select_pairs(train_rows, cfg.pair_selection, verbose=verbose)
    train_set, train_stats = build_preference_dataset(train_rows, tokenizer, **data_kw)
    eval_data = paired_default(cfg, "eval_data", "train_data")  # the task's held-out file only with its train file
    eval_set, eval_stats = (build_preference_dataset(eval_data, tokenizer, split=cfg.eval_split, **data_kw)
                            if eval_data else (None, None))
    if eval_set is not None and cfg.max_eval_pairs:
        eval_set = eval_set[: cfg.max_eval_pairs]
    return train_set, eval_set, train_stats, eval_stats


def precompute_reference(run: Run, cfg: DPOConfig, reference: torch.nn.Module, train_set: list[dict[str, Any]],
                         eval_set: list[dict[str, Any]] | None, train_dl: Any, collate: Any) -> None:
    """Store ``ref_chosen_logps`` / ``ref_rejected_logps`` in every pair the run will draw (all of them, or, when
    ``max_steps`` ends the run inside the first epoch, the prefix of the epoch-0 order it consumes) and in the
    held-out pairs; data parallel: each process computes a contiguous share, gathered on every process.
    ``train_dl`` draws the pairs, or groups of them (``group_responses``: lists of ``train_set``'s very pairs)."""
    # (a run resumed on another process count drew its first steps with the checkpoint's count: bound both)
    processes = max(run.accelerator.num_processes, run.resume_processes)
    items = train_dl.dataset
    drawn = cfg.max_steps * cfg.grad_accum_steps * train_dl.batch_size * processes
    used = list(train_dl.sampler)[:drawn] if 0 < drawn < len(items) else range(len(items))
    picked = [pair for i in used for pair in (items[i] if items is not train_set else [items[i]])]
    for examples in (picked, eval_set or []):
        ref = run.map_sharded(lambda part: reference_logps(reference, part, collate, batch_size=cfg.ref_batch_size,
                                                           device=run.accelerator.device,
                                                           autocast=run.accelerator.autocast), examples)
        for ex, (rc, rr) in zip(examples, ref):
            ex["ref_chosen_logps"], ex["ref_rejected_logps"] = rc, rr
    run.print(f"dpo: reference log-probs of {len(picked)} training and {len(eval_set or [])} held-out pairs "
              "precomputed; reference model freed")


def train_loss(policy: torch.nn.Module, batch: dict[str, torch.Tensor], cfg: DPOConfig,
               reference: torch.nn.Module | None) -> tuple[torch.Tensor, dict[str, float]]:
    """One micro-batch's DPO loss (the mean over its pairs) and its ``rewards/*``, ``logps/*`` stats plus the
    token count."""
    loss, stats, _ = dpo_batch_loss(policy, batch, beta=cfg.beta, loss_type=cfg.loss_type,
                                    label_smoothing=cfg.label_smoothing, reference=reference,
                                    simpo_gamma=cfg.simpo_gamma, sft_weight=cfg.sft_weight)
    out = {k: stats[k] for k in (*STAT_NAMES, "nll_loss") if k in stats}
    out[TOKENS_KEY] = float(batch["chosen_attention_mask"].sum() + batch["rejected_attention_mask"].sum())
    return loss, out


def eval_sums(model: torch.nn.Module, batch: dict[str, torch.Tensor], cfg: DPOConfig,
              reference: torch.nn.Module | None) -> dict[str, torch.Tensor]:
    """Per-pair values (dpo_loss on each pair alone), so the engine's totals / n are exact means over pairs."""
    _, _, lp = dpo_batch_loss(model, batch, beta=cfg.beta, loss_type=cfg.loss_type,
                              label_smoothing=cfg.label_smoothing, reference=reference,
                                    simpo_gamma=cfg.simpo_gamma)
    per_pair: dict[str, list[float]] = {}
    for i in range(lp["chosen_logps"].shape[0]):
        one = {k: v[i:i + 1] for k, v in lp.items()}
        _, stats = pair_loss(one, one["ref_chosen_logps"], one["ref_rejected_logps"], beta=cfg.beta,
                             loss_type=cfg.loss_type, label_smoothing=cfg.label_smoothing, simpo_gamma=cfg.simpo_gamma,
                             sft_weight=cfg.sft_weight)
        for k in ("loss", *STAT_NAMES):
            per_pair.setdefault(k, []).append(stats[k])
    sums = {k: torch.tensor(v, dtype=torch.float64, device=lp["chosen_logps"].device) for k, v in per_pair.items()}
    sums["pairs"] = torch.ones_like(sums["loss"])
    return sums


def evaluate_pairs(run: Run, policy: torch.nn.Module, eval_dl: Any, cfg: DPOConfig,
                   reference: torch.nn.Module | None) -> dict[str, float]:
    """``eval/loss``, ``eval/rewards/*``, ``eval/logps/*``: means over every held-out pair ({} without them)."""
    if eval_dl is None:
        return {}
    totals = run.evaluate(policy, eval_dl, lambda m, b: eval_sums(m, b, cfg, reference))
    n = max(totals.pop("pairs"), 1.0)
    return {f"eval/{k}": v / n for k, v in totals.items()}


def save_policy(run: Run, policy: torch.nn.Module, tokenizer: Any, cfg: DPOConfig) -> None:
    """The policy as a plain HF directory ``models/step-NNNNNNN`` (``save_models``; main process)."""
    state = run.full_state_dict(policy) if cfg.save_models else None  # FSDP: gathered (every process)
    if cfg.save_models and run.is_main:
        save_model_atomic(run.unwrap(policy), tokenizer, run.out / MODELS_DIR / f"step-{run.step:07d}",
                          state_dict=state)
    run.accelerator.wait_for_everyone()


# ----------------------------------------------------------------------------- the stage
def train_dpo(cfg: DPOConfig, resume: bool = False) -> dict[str, Any]:
    """Train ``cfg.model`` with DPO on ``cfg.train_data``; returns the summary (also in summary.json)."""
    # 1. run context: accelerator, seeds, output dir, the checkpoint to resume from (if any)
    run = start_run(cfg, stage="dpo", resume=resume)
    if cfg.save_models:
        run.require_full_weights("save_models (intermediate models written by the main process; set it false)",
                                 gathered=True)

    # 2. tokenizer and the policy; the reference is the same starting model, frozen: a model of its own, the
    #    LoRA policy with its adapter disabled, or, when its log-probs are precomputed in the policy's dtype, the
    #    policy itself before its first update (no second model loaded)
    self_reference = policy_is_reference(cfg)
    tokenizer, policy, reference = load_models(cfg, run.accelerator.device, load_reference=not self_reference)
    reference_model_loaded = reference is not None  # a model of its own (not LoRA's, not the policy itself)
    policy = starting_model(policy, cfg.model, cfg.peft, run.out / BASE_MODEL_DIR, tokenizer, write=run.is_main)
    policy = prepare_for_training(policy, cfg.peft, gradient_checkpointing=cfg.gradient_checkpointing,
                                  base_dtype=base_dtype(cfg.peft, cfg.precision, run.sharded))
    if cfg.peft.enabled and cfg.loss_type not in REFERENCE_FREE:
        # LoRA: the starting model is the policy with its adapter disabled (live: the prepared policy's own modules)
        reference = AdapterDisabled(pre_pass_view(policy, run.accelerator.device) if cfg.precompute_ref else policy)
    if self_reference:
        reference = pre_pass_view(policy, run.accelerator.device)
    run.print(f"dpo: {count_parameters(policy):,} parameters, loss_type {cfg.loss_type}, beta {cfg.beta}"
              + ("; reference-free: no reference model loaded" if reference is None else "")
              + ("; reference log-probs from the starting policy: no reference model loaded" if self_reference else ""))

    # 3. data: validate and tokenise the pairs (prompt ids + response ids + EOS), truncate explicitly (to the
    #    model's positions where max_length is longer)
    cfg = fit_max_length(cfg, policy, tokenizer)
    train_set, eval_set, train_stats, eval_stats = load_pairs(cfg, tokenizer, run.is_main)
    collate = DPOCollator(PreferenceCollator(tokenizer.pad_token_id, padding_side="right"))

    # 4. the training order (a function of seed and epoch only; group_by_length: transformers' megabatches,
    #    rlhf.engine.EpochSampler), then the reference log-probs, once, and the reference model is freed (a resumed
    #    run too: the policy holds the starting weights until setup_training restores the checkpoint's)
    widths = pair_widths(train_set, functools.partial(runs_shared_prompt, policy))
    train_dl, count_fn = pair_loader(run, train_set, widths, collate, group_responses=cfg.group_responses)
    reference_pass_s = 0.0  # the pre-pass's wall time: outside the training loop's, but the same work per pair
    if cfg.precompute_ref and reference is not None:
        t0 = time.perf_counter()
        precompute_reference(run, cfg, reference, train_set, eval_set, train_dl, collate)
        reference_pass_s = time.perf_counter() - t0
        reference = None
    # evaluation sums over every pair, so its order is free: where responses recur, in their order (a prompt's
    # pairs together) with each batch's distinct responses run once; else by length, for little padding
    eval_collate: Any = collate
    if eval_set and len(response_cover(eval_set)[0]) < len(eval_set):
        eval_collate = ResponseCoverCollator(collate, grouped=False)
    elif eval_set:
        eval_set = [eval_set[i] for i in width_order(eval_set, functools.partial(runs_shared_prompt, policy))]
    eval_dl = run.dataloader(eval_set, eval_collate, batch_size=cfg.eval_batch_size) if eval_set else None

    # 5. optimiser and schedule, accelerate preparation, then --resume restores weights/optimiser/RNG/position
    policy, optimizer, train_dl, eval_dl, scheduler = run.setup_training(policy, train_dl, eval_dl)

    def evaluate() -> dict[str, float]:
        return evaluate_pairs(run, policy, eval_dl, cfg, reference)

    # 6. the starting model on held-out pairs (step 0: policy == reference) and the data counts
    initial = run.initial_evaluation(evaluate, data_metrics(train_stats, "pairs"))

    # 7. train: one concatenated policy forward per micro-batch, DPO loss, clip + guard + step, log, eval, save
    pairs_seen = 0
    for micro_batches in run.train_steps(train_dl):
        stats = accumulate_pairs(run, policy, micro_batches, lambda batch: train_loss(policy, batch, cfg, reference),
                                 count_fn)
        stats |= run.optimizer_step(policy, optimizer, scheduler)
        pairs_seen += sum(batch_pairs(b) for b in micro_batches)
        run.track(stats)
        if eval_dl is not None and run.due(cfg.eval_every):
            run.log(evaluate())
        if run.due(cfg.save_every):
            save_policy(run, policy, tokenizer, cfg)  # before the checkpoint: a run killed in between re-saves it
            run.save_checkpoint()

    # 8. the final model dir, then the stage epilogue (checkpoint, held-out evaluation), HF directory, summary.json
    save_policy(run, policy, tokenizer, cfg)
    final = run.final_evaluation(evaluate)
    models = {"0": cfg.model}
    if cfg.save_models:
        found = sorted((run.out / MODELS_DIR).glob("step-*")) if (run.out / MODELS_DIR).is_dir() else []
        models |= {str(int(p.name.split("-")[1])): str(p) for p in found}
    summary: dict[str, Any] = {
        "num_parameters": count_parameters(run.unwrap(policy)),
        "loss_type": cfg.loss_type,
        "beta": cfg.beta,
        "precompute_ref": cfg.precompute_ref,
        "reference_model_loaded": reference_model_loaded,
        "reference_pass_s": reference_pass_s,
        # this run's (a resumed run's: since the resume), over all processes (whole groups: unequal shares)
        "train_pairs": round(run.total_over_processes(pairs_seen)),
        "train_loss": run.last_train_metrics.get("train/loss"),
        "train": run.last_train_metrics,
        "initial_eval": initial,
        "final_eval": final,
        "models": models,
        "data": {"train": train_stats.as_dict(), "eval": eval_stats.as_dict() if eval_stats else None},
        "layout": {"final_model": ".", "models": f"{MODELS_DIR}/step-NNNNNNN",
                   "checkpoints": "checkpoints/step-NNNNNNN"},
    }
    return run.finish(policy, tokenizer, summary)
