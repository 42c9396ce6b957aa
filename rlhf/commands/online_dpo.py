"""``rlhf online_dpo``: online DPO -- preference pairs sampled from the current policy and labelled as training goes.

Offline DPO learns from a fixed set of pairs sampled once from the SFT model; as the policy moves away from it,
those pairs say less and less about the policy's own responses. Online DPO (Guo et al. 2024, "Direct Language
Model Alignment from Online AI Feedback"; TRL's ``OnlineDPOTrainer``) samples fresh pairs every step::

    # 1. sample     two responses per prompt from the CURRENT policy (the shared KV-cache sampler,
    #               rlhf.sampling.sample_batch), seeded by (seed, step) so --resume redraws the same ones
    # 2. label      a reward model or a `module:function` scorer scores both; the higher is chosen
    #               (a tie keeps the first sample as chosen, as TRL); minus missing_eos_penalty without EOS
    # 3. log-probs  the policy (with gradient) and the frozen reference (without) on the sampled sequences
    # 4. DPO step   rl_core.preference.dpo_loss on the labelled pairs (loss_type sigmoid|ipo|cdpo|hinge)

Metrics: TRL's DPO names (``rewards/chosen``, ``rewards/rejected``, ``rewards/margins``, ``rewards/accuracies``,
``logps/chosen``, ``logps/rejected``), plus ``objective/scores`` (mean score of the sampled responses),
``objective/score_margin`` (mean chosen - rejected score), ``objective/kl`` (mean summed log-ratio of the sampled
responses to the reference: the k1 estimate of KL(pi || ref) per response, nats), ``val/response_length``,
``val/eos_fraction``. The output layout is ``rlhf dpo``'s (final model, ``models/step-NNNNNNN`` every
``save_every`` steps, ``checkpoints/``): evaluate it, and its intermediate models, with ``rlhf evaluate``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import torch

from rl_core.infra.config import ConfigError, check, check_positive, option
from rl_core.preference import dpo_loss
from rlhf.engine import TOKENS_KEY, TrainConfig, start_run
from rlhf.models import (FROZEN_DTYPE_HELP, FrozenDtype, count_parameters, disable_dropout, load_causal_lm,
                         load_frozen_lm, load_tokenizer, save_model_atomic)
from rlhf.rollout import decode_responses
from rlhf.sampling import SamplingConfig, load_prompts, sample_batch, sampling_option
from rlhf.scorers import call_scorer, load_scorer
from rlhf.sequence import summed_logprobs

LossType = Literal["sigmoid", "ipo", "cdpo", "hinge"]
MODELS_DIR = "models"
STEP_SEED = 1_000_003


@dataclass
class OnlineDPOConfig(SamplingConfig, TrainConfig):
    """``rlhf online_dpo``: DPO on pairs sampled from the current policy and labelled by a scorer."""

    output_dir: str = option("runs/sentiment/online_dpo", "directory for checkpoints, metrics, models, summary.json")
    model: str = option("runs/sentiment/sft", "policy initialisation and frozen reference: a local directory or hub id")
    reward_model: str = option("runs/sentiment/reward", "labels the pairs: a reward-model directory or "
                               "'module:function' (prompts, responses) -> scores")
    train_prompts: str = option("runs/sentiment/task/rl_prompts_train.jsonl", "training prompts ({'prompt'} rows)")
    train_split: str = option("train", "split of train_prompts")
    max_prompt_length: int = option(64, "prompts longer than this many tokens keep their last tokens")
    max_new_tokens: int = sampling_option("max_new_tokens", 24)
    beta: float = option(0.1, "DPO inverse temperature; higher stays closer to the reference")
    ref_dtype: FrozenDtype = option("fp32", FROZEN_DTYPE_HELP)
    loss_type: LossType = option("sigmoid", "sigmoid (DPO), ipo, cdpo (with label_smoothing), hinge")
    label_smoothing: float = option(0.0, "cdpo: probability that a label is flipped, in [0, 0.5)")
    missing_eos_penalty: float | None = option(None, "subtract this from the score of a response without EOS "
                                               "(TRL's missing_eos_penalty; null = off)")
    reward_batch_size: int = option(64, "pairs per reward-model forward")
    save_models: bool = option(True, "save the policy as an HF directory in models/step-NNNNNNN every save_every "
                               "steps and at the end")
    lr: float = option(5e-5, "peak learning rate (AdamW)")
    batch_size: int = option(32, "prompts per micro-batch per process (two responses each: one pair)")
    lr_scheduler: str = option("linear", "transformers.get_scheduler name: linear, cosine, constant, ...")
    log_every: int = option(1, "log training metrics every N steps")
    max_steps: int = option(50, "optimizer steps (0 = num_epochs passes over the prompts)")

    def __post_init__(self) -> None:
        super().__post_init__()
        check_positive(self, "max_prompt_length", "reward_batch_size")
        check(bool(self.reward_model.strip()), "reward_model must name a reward-model directory or 'module:function'")
        zero = torch.zeros(1)
        try:  # beta, loss_type and label_smoothing have one set of rules, the loss's own
            dpo_loss(zero, zero, zero, zero, self.beta, self.loss_type, self.label_smoothing)
        except ValueError as e:
            raise ConfigError(f"{e} (loss_type {self.loss_type})") from None


def online_pairs_loss(policy: torch.nn.Module, reference: torch.nn.Module, tokenizer: Any, scorer: Any,
                      prompts: list[str], cfg: OnlineDPOConfig, generator: torch.Generator, device: Any
                      ) -> tuple[torch.Tensor, dict[str, float]]:
    """Steps 1-4 for one micro-batch of prompts: sample two responses each, label, DPO loss on the pairs."""
    # 1. sample: [p1, p1, p2, p2, ...] through the KV-cache sampler, in eval mode (no dropout), no gradient
    twice = [p for p in prompts for _ in range(2)]
    was_training = policy.training
    policy.eval()
    rollout = sample_batch(policy, tokenizer, twice, **cfg.sampling_kwargs(), generator=generator,
                           max_prompt_length=cfg.max_prompt_length, device=device)
    policy.train(was_training)
    responses = decode_responses(tokenizer, rollout)

    # 2. label: the scorer's verdict; the higher-scoring response of each pair is chosen
    scores = torch.tensor(call_scorer(scorer, twice, responses, "reward_model"), dtype=torch.float32, device=device)
    ended = rollout.ended_with_eos(tokenizer.eos_token_id)
    if cfg.missing_eos_penalty is not None:
        scores = torch.where(ended, scores, scores - cfg.missing_eos_penalty)
    first, second = scores[0::2], scores[1::2]
    first_chosen = first >= second
    rows = torch.arange(len(prompts), device=device) * 2
    chosen_rows = torch.where(first_chosen, rows, rows + 1)
    rejected_rows = torch.where(first_chosen, rows + 1, rows)

    # 3. log-probs of the sampled sequences: the policy with gradient, the reference without
    logps = summed_logprobs(policy, rollout.input_ids, rollout.attention_mask, rollout.response_mask)
    with torch.no_grad():
        ref_logps = summed_logprobs(reference, rollout.input_ids, rollout.attention_mask, rollout.response_mask)

    # 4. the DPO loss on the labelled pairs
    lengths = rollout.lengths.to(logps.dtype)
    loss, stats = dpo_loss(logps[chosen_rows], logps[rejected_rows], ref_logps[chosen_rows], ref_logps[rejected_rows],
                           cfg.beta, cfg.loss_type, cfg.label_smoothing, chosen_lengths=lengths[chosen_rows],
                           rejected_lengths=lengths[rejected_rows])
    stats.pop("loss")
    stats.update({
        "objective/scores": float(scores.mean()),
        "objective/score_margin": float((scores[chosen_rows] - scores[rejected_rows]).mean()),
        "objective/kl": float((logps.detach() - ref_logps).mean()),
        "val/response_length": float(lengths.mean()),
        "val/eos_fraction": float(ended.float().mean()),
        TOKENS_KEY: float(rollout.attention_mask.sum()),
    })
    return loss, stats


def train_online_dpo(cfg: OnlineDPOConfig, resume: bool = False) -> dict[str, Any]:
    """Train ``cfg.model`` with online DPO on ``cfg.train_prompts``; returns the summary (also in summary.json)."""
    # 1. run context: accelerator, seeds, output dir, the checkpoint to resume from (if any)
    run = start_run(cfg, stage="online_dpo", resume=resume)
    if cfg.save_models:
        run.require_full_weights("save_models (intermediate models written by the main process; set it false)")

    # 2. tokenizer, policy, the frozen reference (the same starting model) and the labeller
    tokenizer = load_tokenizer(cfg.model, padding_side="left")
    policy = load_causal_lm(cfg.model, tokenizer)
    device = run.accelerator.device
    reference = load_frozen_lm(cfg.model, tokenizer, cfg.ref_dtype, device)
    disable_dropout(policy)
    disable_dropout(reference)
    scorer = load_scorer(cfg.reward_model, device=device, batch_size=cfg.reward_batch_size, what="reward_model",
                         dtype=cfg.ref_dtype)
    run.print(f"online_dpo: {count_parameters(policy):,} parameters, loss_type {cfg.loss_type}, beta {cfg.beta}, "
              f"labels from {cfg.reward_model}")

    # 3. prompts; each step draws batch_size of them (x grad_accum_steps) in a (seed, epoch) order
    prompts = load_prompts(cfg.train_prompts, tokenizer, split=cfg.train_split, skip_invalid=cfg.skip_invalid,
                           what="train_prompts")
    train_dl = run.dataloader(prompts, list, shuffle=True)

    # 4. optimiser and schedule, accelerate preparation, then --resume restores weights/optimiser/RNG/position
    policy, optimizer, train_dl, _, scheduler = run.setup_training(policy, train_dl)

    def save_policy() -> None:
        if cfg.save_models and run.is_main:
            save_model_atomic(run.unwrap(policy), tokenizer,
                              run.out / MODELS_DIR / f"step-{run.step:07d}")
        run.accelerator.wait_for_everyone()

    # 5. train: sample pairs from the current policy, label them, DPO step, log, save
    for micro_batches in run.train_steps(train_dl):
        rank = run.accelerator.process_index
        generator = torch.Generator().manual_seed((cfg.seed * STEP_SEED + run.step) * 4 + rank * 2 ** 40)
        stats = run.accumulate(policy, micro_batches, lambda batch: online_pairs_loss(
            policy, reference, tokenizer, scorer, list(batch), cfg, generator, device))
        stats |= run.optimizer_step(policy, optimizer, scheduler)
        run.track(stats)
        if run.due(cfg.save_every):
            save_policy()
            run.save_checkpoint()

    # 6. the final model dir, checkpoint, HF directory, summary.json
    save_policy()
    run.final_evaluation(lambda: {})
    models = {"0": cfg.model}
    if cfg.save_models and (run.out / MODELS_DIR).is_dir():
        models |= {str(int(p.name.split("-")[1])): str(p) for p in sorted((run.out / MODELS_DIR).glob("step-*"))
                   if int(p.name.split("-")[1]) > 0}
    summary: dict[str, Any] = {
        "num_parameters": count_parameters(run.unwrap(policy)),
        "loss_type": cfg.loss_type, "beta": cfg.beta, "reward_model": cfg.reward_model,
        "train_loss": run.last_train_metrics.get("train/loss"), "train": run.last_train_metrics, "models": models,
        "layout": {"final_model": ".", "models": f"{MODELS_DIR}/step-NNNNNNN", "checkpoints": "checkpoints/step-NNNNNNN"},
    }
    return run.finish(policy, tokenizer, summary)
