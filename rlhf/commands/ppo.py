"""RLHF with PPO -- and the critic-free variants RLOO, GRPO and REINFORCE -- on the shared RL core.

A language model writing a response is an agent in an MDP: the state is the prompt plus the tokens so far, the
action the next token; the reward is a per-token KL penalty towards a frozen reference plus a sequence score on
the last token (Ziegler et al. 2019; Stiennon et al. 2020; Ouyang et al. 2022; seed notes sec. 6.1.1). Every
piece of RL math comes from :mod:`rl_core` -- this module only moves tensors between the models and the core.

One training step (``train_ppo``, phases numbered in the code)::

    # 1. generate          batch_size prompts x num_samples_per_prompt responses, KV-cache sampler (rlhf.rollout)
    # 2. score             reward model or `module:function` on the decoded (prompt, response) pairs
    #                      (minus missing_eos_penalty for responses that never emitted EOS, as TRL)
    # 3. reference logprobs  frozen reference; old logprobs are the sampler's own, old values the critic's
    # 4. KL-shaped rewards rl_core.kl.kl_shaped_rewards: -kl_coef * KL_t on every response token, + score on
    #                      the last one (nothing after EOS); fixed or adaptive kl_coef
    # 5. GAE               rl_core.advantages.gae (ppo), leave_one_out_advantages (rloo), group_advantages (grpo),
    #                      reward_to_go minus a baseline (reinforce)
    # 6. PPO epochs        rl_core.ppo.ppo_update with an `evaluate` that re-runs policy (+ critic) on a minibatch

Algorithms (``algo``):

* ``ppo``: token-level GAE (gamma 1, lam 0.95) with a critic; advantages whitened over the whole batch (masked);
  clipped surrogate + clipped value loss. The critic is a separate value model initialised from the reward
  model (``critic: reward_model``, the default of "The N+ Implementation Details of RLHF with PPO": the reward
  model's backbone and score head applied at every position), or a linear head on the policy's last hidden
  state (``critic: value_head``; one forward gives logits and values).
* ``rloo``: k samples per prompt; sequence reward ``score - kl_coef * sum_t KL_t`` (the row sum of the shaped
  rewards); advantage = reward minus the mean of the other k-1 samples' (Ahmadian et al. 2024), the same for
  every token; PPO clip loss (TRL's RLOO).
* ``grpo``: k samples per prompt; advantage = (score - group mean) / group std (Shao et al. 2024); PPO clip
  loss. KL follows TRL's GRPO convention by default (``grpo_kl: loss``): no KL in the reward, a per-token k3
  penalty ``kl_coef * k3(pi, ref)`` added to the loss (TRL's ``beta``; ``rl_core.ppo.ppo_update``'s
  ``ref_kl_coef``); ``grpo_kl: reward`` instead group-normalises the KL-shaped sequence reward
  ``score - kl_coef * sum_t KL_t``, like RLOO. (configs/sentiment/grpo.yaml uses ``reward``: on that task the
  token-mean loss penalty lets responses grow and lose grammaticality; the numbers are in the config.)
* ``reinforce``: REINFORCE with baseline (seed notes sec. 2.5): per-token reward-to-go of the shaped rewards
  minus a baseline -- the batch's mean return (``batch_mean``, the algorithm box of sec. 2.5) or a moving
  average of it over steps (``moving_average``); plain policy-gradient loss, one epoch.

Output directory (besides ``config.yaml``, ``metrics.jsonl``, ``summary.json`` of :mod:`rlhf.engine`)::

    output_dir/                   the final policy as a plain HF directory (safetensors, config, tokenizer)
    output_dir/critic/            the final value model (critic: reward_model), an HF sequence-classification dir
    output_dir/models/step-NNNNNNN/  the policy every save_every steps (plain HF dirs: evaluate or plot them)
    output_dir/checkpoints/step-NNNNNNN/  accelerate state for --resume (latest keep_checkpoints kept)
    output_dir/eval/step-NNNNNNN.jsonl    held-out prompts, responses and their scores at each evaluation

Held-out evaluation (step 0 = the SFT model, every ``eval_every`` steps, and at the end) logs ``eval/score``
(reward), ``eval/gold_score`` (``gold_judge``), ``eval/kl`` (mean summed k1 KL to the reference, nats per
response), ``eval/grammatical`` (``grammar_check``), ``eval/response_length`` and ``eval/eos_fraction``;
``summary.json`` holds the whole curve (``eval_curve``). Training metrics use TRL's names: ``objective/kl``,
``objective/scores``, ``objective/rlhf_reward``, ``objective/non_score_reward``, ``objective/entropy``,
``policy/approxkl``, ``policy/clipfrac``, ``policy/entropy``, ``loss/policy``, ``loss/value``, ``val/ratio``,
``val/num_eos_tokens``, ``val/clipfrac``, ``val/explained_variance`` (the last three and ``loss/value`` only with
a critic), ``objective/kl_coef``, plus ``time/rollout_s``, ``time/step_s``, ``time/step_cpu_s`` and
``train/tokens_per_second``
(response tokens per second of step time).

A "step" is one rollout batch and its update (``ppo_epochs`` passes of minibatch gradient steps); ``max_steps``
counts those. Sampling noise and minibatch order are seeded by ``(seed, step)``, so ``--resume`` from a
checkpoint reproduces the uninterrupted run.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import torch

from rl_core.infra.config import UserError, check, check_positive, check_range, option
from rl_core.infra.guard import NonFiniteGuard, guarded_clip_grad_norm
from rlhf.engine import TrainConfig

Algo = Literal["ppo", "rloo", "grpo", "reinforce"]
Critic = Literal["reward_model", "value_head"]
STEP_SEED = 1_000_003


# ----------------------------------------------------------------------------- config
@dataclass
class PPOConfig(TrainConfig):
    """``rlhf ppo``: RL fine-tuning of a causal LM against a reward model or function."""

    output_dir: str = option("runs/sentiment/ppo", "directory for checkpoints, metrics, models and summary.json")
    # models
    model: str = option("runs/sentiment/sft", "policy initialisation (the SFT model): a local directory or hub id")
    ref_model: str | None = option(None, "frozen reference model of the KL penalty (null = model)")
    reward_model: str = option("runs/sentiment/reward", "reward: a reward-model directory, or 'module:function' "
                               "called on (prompts, responses) -> scores")
    critic: Critic = option("reward_model", "ppo critic: reward_model (a value model initialised from "
                            "critic_model) or value_head (a linear head on the policy's last hidden state)")
    critic_model: str | None = option(None, "critic initialisation for critic: reward_model (null = reward_model; "
                                      "a causal-LM directory gets a new score head)")
    # data
    train_prompts: str = option("runs/sentiment/task/rl_prompts_train.jsonl", "training prompts ({'prompt'} rows; "
                                "any source rlhf.data reads)")
    test_prompts: str | None = option("runs/sentiment/task/rl_prompts_test.jsonl",
                                      "held-out prompts for evaluation (null = no evaluation)")
    train_split: str = option("train", "split of train_prompts (save_to_disk DatasetDicts and hub data sets)")
    test_split: str = option("test", "split of test_prompts")
    max_prompt_length: int = option(64, "prompts longer than this many tokens keep their last tokens")
    num_eval_prompts: int = option(200, "evaluate on at most this many held-out prompts (0 = all)")
    eval_batch_size: int = option(100, "prompts per sampling batch during evaluation")
    # sampling
    max_new_tokens: int = option(24, "most tokens sampled per response")
    temperature: float = option(1.0, "sampling temperature (the trained log-probs are of logits / temperature)")
    top_k: int = option(0, "sample from the k most likely tokens only (0 = off)")
    top_p: float = option(1.0, "nucleus sampling mass (1 = off)")
    # algorithm
    algo: Algo = option("ppo", "ppo, rloo, grpo or reinforce")
    num_samples_per_prompt: int = option(1, "responses sampled per prompt (k; rloo and grpo need >= 2)")
    ppo_epochs: int = option(4, "passes over each rollout batch (reinforce: 1)")
    minibatch_size: int = option(32, "responses per gradient step inside a PPO epoch")
    micro_batch_size: int | None = option(None, "split each minibatch into micro-batches of this many rows "
                                          "(gradient accumulation; null = whole minibatch)")
    clip_eps: float = option(0.2, "PPO ratio clip")
    value_clip_eps: float | None = option(0.2, "clip value predictions around the rollout's values (null = off)")
    vf_coef: float = option(0.1, "value-loss coefficient")
    ent_coef: float = option(0.0, "entropy-bonus coefficient")
    gamma: float = option(1.0, "discount over response tokens")
    lam: float = option(0.95, "GAE lambda")
    target_kl: float | None = option(None, "stop a step's PPO epochs early when KL(pi_old || pi) > 1.5 x this")
    whiten_advantages: bool = option(True, "whiten ppo advantages over the whole batch (masked) before the update")
    # reward shaping
    kl_coef: float = option(0.05, "KL penalty coefficient (the initial value when adaptive_kl)")
    kl_estimator: Literal["k1", "k3"] = option("k1", "per-token KL estimator in the reward: k1 (log-ratio) or k3")
    adaptive_kl: bool = option(False, "adapt kl_coef towards kl_target (Ziegler et al. 2019)")
    kl_target: float = option(6.0, "adaptive KL: target mean sequence KL (nats)")
    kl_horizon: float = option(10000.0, "adaptive KL: horizon in responses")
    missing_eos_penalty: float | None = option(None, "subtract this from the score of a response that never "
                                               "emitted EOS (TRL's missing_eos_penalty; null = off)")
    whiten_rewards: bool = option(False, "whiten the shaped per-token rewards (masked, mean kept; TRL's "
                                  "whiten_rewards)")
    grpo_kl: Literal["loss", "reward"] = option("loss", "grpo: KL as a k3 penalty in the loss (TRL) or in the reward")
    grpo_scale_std: bool = option(True, "grpo: divide group-centred scores by the group std (false: Dr. GRPO)")
    reinforce_baseline: Literal["batch_mean", "moving_average"] = option(
        "moving_average", "reinforce baseline: this batch's mean return, or a moving average over steps")
    baseline_decay: float = option(0.9, "reinforce moving-average baseline: weight of the old value")
    # evaluation
    gold_judge: str | None = option(None, "'module:function' gold scorer for evaluation, e.g. "
                                    "rlhf.tasks.sentiment:gold_judge (null = none)")
    grammar_check: str | None = option(None, "'module:function' (prompts, responses) -> fraction grammatical, e.g. "
                                       "rlhf.tasks.sentiment:grammatical_fraction (null = none)")
    reward_batch_size: int = option(64, "pairs per reward-model forward")
    # engine defaults that differ for RL
    lr: float = option(3e-5, "peak learning rate (AdamW), policy and critic")
    batch_size: int = option(64, "prompts per rollout (times grad_accum_steps; each sampled k times)")
    lr_scheduler: str = option("linear", "transformers.get_scheduler name, stepped once per rollout step")
    log_every: int = option(1, "log training metrics every N steps")
    max_steps: int = option(100, "rollout steps (0 = num_epochs passes over the prompts)")

    def __post_init__(self) -> None:
        super().__post_init__()
        check_positive(self, "max_prompt_length", "max_new_tokens", "num_samples_per_prompt", "ppo_epochs",
                       "minibatch_size", "eval_batch_size", "reward_batch_size", "kl_target", "kl_horizon")
        check_positive(self, "num_eval_prompts", "kl_coef", "vf_coef", "ent_coef", allow_zero=True)
        check(self.temperature > 0, f"temperature must be > 0, got {self.temperature!r}")
        check_range(self, "top_p", 0.0, 1.0)
        check(self.top_p > 0, "top_p must be > 0")
        check(self.top_k >= 0, f"top_k must be >= 0, got {self.top_k!r}")
        check_range(self, "gamma", 0.0, 1.0)
        check_range(self, "lam", 0.0, 1.0)
        check_range(self, "baseline_decay", 0.0, 1.0)
        check(self.clip_eps > 0, f"clip_eps must be > 0, got {self.clip_eps!r}")
        check(self.value_clip_eps is None or self.value_clip_eps > 0, "value_clip_eps must be > 0 or null")
        check(self.target_kl is None or self.target_kl > 0, "target_kl must be > 0 or null")
        check(self.micro_batch_size is None or self.micro_batch_size > 0, "micro_batch_size must be > 0 or null")
        check(bool(self.model.strip()), "model must name the policy's starting model")
        check(bool(self.reward_model.strip()), "reward_model must name a reward-model directory or 'module:function'")
        if self.algo in ("rloo", "grpo"):
            check(self.num_samples_per_prompt >= 2,
                  f"algo {self.algo} compares the k samples of a prompt: num_samples_per_prompt must be >= 2, "
                  f"got {self.num_samples_per_prompt}")
        if self.algo == "reinforce":
            check(self.ppo_epochs == 1, "algo reinforce is on-policy (no ratio correction): set ppo_epochs: 1")
        if self.algo == "ppo" and self.critic == "reward_model":
            from rlhf.scorers import is_function_ref

            check(self.critic_model is not None or not is_function_ref(self.reward_model),
                  "critic: reward_model initialises the critic from a reward-model directory, but reward_model is "
                  "a function; set critic_model, or critic: value_head")

    @property
    def rollout_prompts(self) -> int:
        """Prompts per step (``batch_size * grad_accum_steps``); the rollout has ``k`` times as many rows."""
        return self.batch_size * self.grad_accum_steps

    @property
    def loss_kind(self) -> str:
        """The rl_core.ppo_update loss: the clipped surrogate, or plain policy gradient for reinforce."""
        return "pg" if self.algo == "reinforce" else "clip"


# ----------------------------------------------------------------------------- models
class ValueModel(torch.nn.Module):
    """Per-token values from a sequence-classification model (a reward model): its backbone's hidden state at
    EVERY position through its score head, ``[B, T]`` (a reward model reads only the last real position)."""

    def __init__(self, model: torch.nn.Module):
        super().__init__()
        if not hasattr(model, "score") or not hasattr(model, model.base_model_prefix):
            raise UserError(f"critic: {type(model).__name__} has no backbone + 'score' head to read values from")
        self.model = model

    def forward(self, input_ids: torch.Tensor, attention_mask: torch.Tensor) -> torch.Tensor:
        from rlhf.sequence import position_ids_from_mask

        backbone = getattr(self.model, self.model.base_model_prefix)
        hidden = backbone(input_ids=input_ids, attention_mask=attention_mask,
                          position_ids=position_ids_from_mask(attention_mask), use_cache=False).last_hidden_state
        return self.model.score(hidden).squeeze(-1).float()


class PolicyAndCritic(torch.nn.Module):
    """Everything that is trained, as one module (one optimizer, one ``accelerate.prepare``): the policy LM and,
    for ppo, a critic -- a separate :class:`ValueModel` or a linear ``value_head`` on the policy trunk."""

    def __init__(self, policy: torch.nn.Module, critic: ValueModel | None = None, value_head: bool = False):
        super().__init__()
        self.policy = policy
        self.critic = critic
        self.value_head: torch.nn.Linear | None = None
        if value_head:
            hidden = policy.get_input_embeddings().weight.shape[1]
            self.value_head = torch.nn.Linear(hidden, 1)
            # N+ implementation details: value head initialised with std 1/sqrt(d+1), bias 0.
            torch.nn.init.normal_(self.value_head.weight, std=1.0 / math.sqrt(hidden + 1))
            torch.nn.init.zeros_(self.value_head.bias)

    @property
    def has_values(self) -> bool:
        return self.critic is not None or self.value_head is not None

    def forward(self, input_ids: torch.Tensor, attention_mask: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``(logits [B, T, V], values [B, T] or None)`` with explicit position ids (padding-side independent)."""
        from rlhf.sequence import position_ids_from_mask

        out = self.policy(input_ids=input_ids, attention_mask=attention_mask,
                          position_ids=position_ids_from_mask(attention_mask), use_cache=False,
                          output_hidden_states=self.value_head is not None)
        values = None
        if self.value_head is not None:
            values = self.value_head(out.hidden_states[-1]).squeeze(-1).float()
        elif self.critic is not None:
            values = self.critic(input_ids, attention_mask)
        return out.logits, values


# ----------------------------------------------------------------------------- data
def load_prompts(source: str, tokenizer: Any, *, split: str, skip_invalid: bool) -> list[str]:
    """Prompt strings of a ``{"prompt"}`` source; chat-message prompts are rendered with the chat template and
    the generation prompt (as SFT renders them, via trl's ``apply_chat_template``)."""
    from rlhf.data import is_conversational_value, load_rows

    rows = load_rows(source, fields={"prompt": "text_or_messages"}, split=split, skip_invalid=skip_invalid)
    prompts = []
    for row in rows.rows:
        prompt = row["prompt"]
        if is_conversational_value(prompt):
            from trl.data_utils import apply_chat_template

            prompt = apply_chat_template({"prompt": prompt}, tokenizer)["prompt"]
        prompts.append(prompt)
    return prompts


def _step_generator(seed: int, step: int, stream: int, rank: int = 0) -> torch.Generator:
    """RNG for one step's sampling (stream 0), minibatch order (1) or evaluation (2): a function of
    (seed, step) only, so a resumed run draws exactly what the uninterrupted run drew. ``rank`` (the
    process index under data parallelism) gives each process its own sampling noise for its own prompts;
    process 0 draws what a single process draws."""
    return torch.Generator().manual_seed((seed * STEP_SEED + step) * 3 + stream + rank * 2 ** 40)


# ----------------------------------------------------------------------------- the stage
def train_ppo(cfg: PPOConfig, resume: bool = False) -> dict[str, Any]:
    """RL fine-tuning of ``cfg.model`` (see the module docstring); returns the summary (also summary.json)."""
    from rl_core.advantages import gae, group_advantages, leave_one_out_advantages, reward_to_go
    from rl_core.kl import AdaptiveKLController, FixedKLController, kl_shaped_rewards
    from rl_core.masked import masked_mean, masked_whiten
    from rl_core.ppo import ppo_update
    from rlhf.engine import start_run
    from rlhf.models import count_parameters, load_causal_lm, load_reward_model, load_tokenizer, save_model_atomic
    from rlhf.rollout import decode_responses, encode_prompts, sample
    from rlhf.scorers import call_scorer, load_function, load_scorer
    from rlhf.sequence import forward_logits, gather_token_logprobs, last_token_index, token_entropy

    # 0. run context, models, scorers, prompts, optimiser; --resume restores weights/optimiser/position
    run = start_run(cfg, stage=cfg.algo, resume=resume)
    run.require_full_weights("sampling rollouts (each process generates for its own prompts)")
    device = run.accelerator.device
    scorer = load_scorer(cfg.reward_model, device=device, batch_size=cfg.reward_batch_size, what="reward_model")
    gold = load_function(cfg.gold_judge, "gold_judge") if cfg.gold_judge else None
    grammar = load_function(cfg.grammar_check, "grammar_check") if cfg.grammar_check else None
    tokenizer = load_tokenizer(cfg.model, padding_side="left")
    eos_id, pad_id = tokenizer.eos_token_id, tokenizer.pad_token_id
    policy = load_causal_lm(cfg.model, tokenizer)
    ref = load_causal_lm(cfg.ref_model or cfg.model, tokenizer).requires_grad_(False).eval().to(device)
    critic = None
    if cfg.algo == "ppo" and cfg.critic == "reward_model":
        critic = ValueModel(load_reward_model(cfg.critic_model or cfg.reward_model, tokenizer))
    model = PolicyAndCritic(policy, critic, value_head=cfg.algo == "ppo" and cfg.critic == "value_head")
    model.eval()  # no dropout anywhere in RL: rollout, old and new log-probs must come from one function
    train_prompts = load_prompts(cfg.train_prompts, tokenizer, split=cfg.train_split, skip_invalid=cfg.skip_invalid)
    test_prompts = (load_prompts(cfg.test_prompts, tokenizer, split=cfg.test_split, skip_invalid=cfg.skip_invalid)
                    if cfg.test_prompts else [])
    if cfg.num_eval_prompts:
        test_prompts = test_prompts[: cfg.num_eval_prompts]
    run.print(f"{cfg.algo}: policy {count_parameters(policy):,} parameters"
              + (f", critic {count_parameters(critic):,}" if critic is not None else "")
              + f"; {len(train_prompts)} train prompts, {len(test_prompts)} test prompts")

    prompt_dl = run.dataloader(train_prompts, list, shuffle=True)
    model, optimizer, prompt_dl, _, scheduler = run.setup_training(model, prompt_dl)
    trained = run.accelerator.unwrap_model(model)
    kl_ctl = (AdaptiveKLController(cfg.kl_coef, cfg.kl_target, cfg.kl_horizon) if cfg.adaptive_kl
              else FixedKLController(cfg.kl_coef))
    kl_ctl.value = float(run.extra_state.get("kl_coef", kl_ctl.value))
    k, T = cfg.num_samples_per_prompt, cfg.temperature
    rank = run.accelerator.process_index  # data parallel: each process rolls out its own share of the prompts
    sampling = dict(max_new_tokens=cfg.max_new_tokens, eos_token_id=eos_id, pad_token_id=pad_id, temperature=T,
                    top_k=cfg.top_k, top_p=cfg.top_p)

    def evaluate_now() -> dict[str, float]:
        metrics = evaluate_policy(trained.policy, ref, tokenizer, test_prompts, cfg, scorer, gold, grammar,
                                  out_file=run.out / "eval" / f"step-{run.step:07d}.jsonl" if run.is_main else None)
        run.log(metrics)
        curve = run.extra_state.setdefault("eval_curve", [])
        curve.append({"step": run.step, **metrics})
        return metrics

    # The starting (SFT) model on held-out prompts: step 0 of the gold-score-vs-KL curve.
    if test_prompts and run.step == 0:
        evaluate_now()

    # The non-finite guard of the optimizer steps ppo_update takes: a NaN/inf gradient is dropped (AdamW skips
    # parameters whose grad is None), or stops the run under on_nonfinite: stop. Checkpointed, so a resumed run
    # counts on.
    guard = NonFiniteGuard(cfg.algo, cfg.on_nonfinite, update="minibatch update", warn=run.print)
    guard.skipped = int(run.extra_state.get("skipped_minibatches", 0))
    clip_grad_norm = guarded_clip_grad_norm(guard, run.accelerator.clip_grad_norm_, where=lambda: f"step {run.step + 1}")

    for prompt_groups in run.train_steps(prompt_dl):
        prompts = [p for group in prompt_groups for p in group for _ in range(k)]  # k consecutive copies each
        step = run.step + 1
        t_start, cpu_start = time.perf_counter(), time.process_time()

        # 1. generate: KV-cache sampling from the current policy; masks end at each row's first EOS
        ids, attn, _ = encode_prompts(tokenizer, prompts, max_prompt_length=cfg.max_prompt_length, device=device)
        rollout = sample(trained.policy, ids, attn, generator=_step_generator(cfg.seed, step, 0, rank), **sampling)
        P, input_ids, attention_mask = rollout.prompt_length, rollout.input_ids, rollout.attention_mask
        mask = rollout.token_mask  # [N, L], 1 on response tokens up to and including the first EOS
        responses = decode_responses(tokenizer, rollout)
        t_generated = time.perf_counter()

        # 2. score: reward model / function on the decoded pairs; penalise responses that never ended
        scores = torch.tensor(call_scorer(scorer, prompts, responses, "reward_model"), device=device)
        ended = rollout.ended_with_eos(eos_id)
        if cfg.missing_eos_penalty is not None:
            scores = torch.where(ended, scores, scores - cfg.missing_eos_penalty)

        # 3. reference logprobs; old logprobs are the sampler's (equal to a fresh forward's), old values the critic's
        with torch.no_grad():
            ref_logits = forward_logits(ref, input_ids, attention_mask) / T
            ref_logprobs = gather_token_logprobs(ref_logits, input_ids)[:, P - 1:] * mask
            old_logprobs = rollout.logprobs
            old_values = None
            if trained.has_values:
                old_values = trained(input_ids, attention_mask)[1][:, P - 1:-1] * mask  # V(prompt + y_<t)

        # 4. KL-shaped rewards: -kl_coef * KL_t on every response token, + score on the last one
        rewards, shaped = kl_shaped_rewards(scores, old_logprobs, ref_logprobs, mask, kl_ctl.value, cfg.kl_estimator)
        if cfg.whiten_rewards:
            rewards = masked_whiten(rewards, mask, shift_mean=False)

        # 5. GAE (ppo), or the critic-free baselines of rloo / grpo / reinforce
        batch: dict[str, torch.Tensor] = {"input_ids": input_ids, "attention_mask": attention_mask,
                                          "old_logprobs": old_logprobs, "mask": mask}
        if cfg.algo == "ppo":
            # The episode ends at the last response token: V after it is 0 (terminated, no bootstrap).
            last = torch.arange(mask.shape[1], device=device) == last_token_index(mask).unsqueeze(-1)
            next_values = torch.cat([old_values[:, 1:], torch.zeros_like(old_values[:, :1])], dim=1)
            advantages, returns = gae(rewards, old_values, next_values, last, last, cfg.gamma, cfg.lam, mask)
            if cfg.whiten_advantages:
                advantages = masked_whiten(advantages, mask)
            batch.update(advantages=advantages, returns=returns, old_values=old_values)
        elif cfg.algo == "rloo":
            sequence_rewards = rewards.sum(-1)  # score - kl_coef * sum_t KL_t
            batch["advantages"] = leave_one_out_advantages(sequence_rewards, k)
        elif cfg.algo == "grpo":
            group_scores = scores if cfg.grpo_kl == "loss" else rewards.sum(-1)
            batch["advantages"] = group_advantages(group_scores, k, normalize_std=cfg.grpo_scale_std)
            if cfg.grpo_kl == "loss":
                batch["ref_logprobs"] = ref_logprobs
        else:  # reinforce: G_t - b, with G_t the reward-to-go and b a baseline on the sequence return G_0
            returns = reward_to_go(rewards, cfg.gamma) * mask
            batch_return = run.mean_over_processes(float(returns[:, 0].mean()))  # over every process's rollout
            if cfg.reinforce_baseline == "batch_mean":
                baseline = batch_return
            else:  # moving average of past batches' mean return (this batch enters after use: no self-bias)
                baseline = float(run.extra_state.get("baseline", batch_return))
                run.extra_state["baseline"] = cfg.baseline_decay * baseline + (1 - cfg.baseline_decay) * batch_return
            batch["advantages"] = (returns - baseline) * mask

        # 6. PPO epochs: rl_core.ppo_update re-evaluates minibatches under the current policy (+ critic)
        def evaluate(mb: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
            logits, values = model(mb["input_ids"], mb["attention_mask"])
            logits = logits[:, P - 1:] / T  # the response positions only (and their next-token targets)
            logprobs = gather_token_logprobs(logits, mb["input_ids"][:, P - 1:])
            entropy = token_entropy(logits if cfg.ent_coef else logits.detach())  # in the loss only via ent_coef
            return logprobs, entropy, None if values is None else values[:, P - 1:-1]

        update = ppo_update(
            evaluate, batch, optimizer, [p for p in model.parameters() if p.requires_grad],
            n_epochs=cfg.ppo_epochs, minibatch_size=cfg.minibatch_size, micro_batch_size=cfg.micro_batch_size,
            clip_eps=cfg.clip_eps, vf_coef=cfg.vf_coef, ent_coef=cfg.ent_coef,
            max_grad_norm=cfg.max_grad_norm or None, target_kl=cfg.target_kl,
            value_clip_eps=cfg.value_clip_eps if trained.has_values else None,
            loss_kind=cfg.loss_kind, ref_kl_coef=kl_ctl.value if cfg.algo == "grpo" and cfg.grpo_kl == "loss" else 0.0,
            generator=_step_generator(cfg.seed, step, 1), backward=run.accelerator.backward,
            clip_grad_norm=clip_grad_norm, reduce_stat=run.mean_over_processes)
        scheduler.step()
        # the controller sees the KL of the whole (all-process) rollout, so every process keeps one kl_coef
        kl_ctl.update(run.mean_over_processes(shaped["kl"]), len(prompts) * run.accelerator.num_processes)
        run.advance_step()  # one rollout step done (ppo_update took the optimizer steps): run.step == step
        run.extra_state["kl_coef"] = kl_ctl.value
        run.extra_state["skipped_minibatches"] = guard.skipped

        t_end = time.perf_counter()
        critic_metrics = {"loss/value": update["value_loss"], "val/clipfrac": update.get("value_clipfrac", 0.0),
                          "val/explained_variance": update["explained_variance"]} if trained.has_values else {}
        run.track({
            "objective/kl": shaped["kl"],
            "objective/scores": float(scores.mean()),
            "objective/non_score_reward": shaped["non_score_reward"],
            "objective/rlhf_reward": shaped["scores"] + shaped["non_score_reward"],
            "objective/entropy": float((-old_logprobs * mask).sum(-1).mean()),
            "objective/kl_coef": kl_ctl.value,
            "policy/approxkl": update["approx_kl"],
            "policy/clipfrac": update.get("clipfrac", 0.0),
            "policy/entropy": update["entropy"],
            "loss/policy": update["policy_loss"],
            **critic_metrics,
            "val/ratio": update["ratio"],
            "val/num_eos_tokens": float((rollout.response_ids == eos_id).sum()),
            "val/response_length": float(mask.sum(-1).mean()),
            "val/advantages_mean": float(masked_mean(batch["advantages"], mask if batch["advantages"].dim() == 2
                                                     else None)),
            "train/loss": update["loss"],
            "train/grad_norm": update["grad_norm"],
            "train/learning_rate": float(optimizer.param_groups[0]["lr"]),
            "train/early_stopped": update["early_stopped"],
            "train/skipped_minibatches": float(guard.skipped),
            "time/rollout_s": t_generated - t_start,
            "time/step_s": t_end - t_start,
            "time/step_cpu_s": time.process_time() - cpu_start,  # CPU seconds: comparable on a shared machine
            "train/tokens_per_second": float(mask.sum()) / max(t_end - t_start, 1e-9),  # response tokens
        })
        if test_prompts and run.due(cfg.eval_every):
            evaluate_now()
        if run.due(cfg.save_every):
            # the model dir before the checkpoint: a run killed in between re-saves it on resume
            if run.is_main:
                save_model_atomic(trained.policy, tokenizer, run.out / "models" / f"step-{run.step:07d}")
            run.save_checkpoint()

    # 7. final checkpoint, held-out evaluation, the plain HF model directories and summary.json
    run.save_checkpoint()
    final = evaluate_now() if test_prompts else {}
    if run.is_main and trained.critic is not None:
        save_model_atomic(trained.critic.model, tokenizer, run.out / "critic")
    curve = run.extra_state.get("eval_curve", [])
    initial = curve[0] if curve and curve[0]["step"] == 0 else {}
    summary: dict[str, Any] = {
        "algo": cfg.algo,
        "num_parameters": count_parameters(trained.policy),
        "final_eval": final,
        "initial_eval": initial,
        "eval_curve": curve,
        "kl_coef": kl_ctl.value,
        "train": run.last_train_metrics,
        "layout": {"final_model": ".", "models": "models/step-NNNNNNN", "checkpoints": "checkpoints/step-NNNNNNN",
                   "eval_samples": "eval/step-NNNNNNN.jsonl",
                   "critic": "critic" if trained.critic is not None else None},
    }
    return run.finish(trained.policy, tokenizer, summary)




# ----------------------------------------------------------------------------- evaluation
@torch.no_grad()
def evaluate_policy(policy: torch.nn.Module, ref: torch.nn.Module, tokenizer: Any, prompts: list[str], cfg: PPOConfig,
                    scorer: Any, gold: Any = None, grammar: Any = None, *, out_file: Path | None = None
                    ) -> dict[str, float]:
    """Sample one response per held-out prompt (the same sampling noise at every evaluation) and measure it.

    Returns ``eval/score`` (the training reward), ``eval/gold_score`` (with ``gold``), ``eval/kl`` (mean over
    prompts of the summed per-token log-ratio log pi - log ref of the sampled response, both at the sampling
    ``temperature``: a k1 estimate of the sequence KL(pi || ref) in nats), ``eval/grammatical`` (with
    ``grammar``), ``eval/response_length`` and ``eval/eos_fraction``. Writes the prompts, responses and scores
    to ``out_file`` when given. Sampling and KL are :mod:`rlhf.commands.evaluate`'s (:func:`~rlhf.commands.evaluate.sample_responses`,
    :func:`~rlhf.commands.evaluate.sequence_kl` with the sampler's own log-probs for pi).
    """
    from rlhf.commands.evaluate import sample_responses, sequence_kl
    from rlhf.scorers import call_scorer

    samples = sample_responses(policy, tokenizer, prompts, max_new_tokens=cfg.max_new_tokens,
                               temperature=cfg.temperature, top_k=cfg.top_k, top_p=cfg.top_p,
                               batch_size=cfg.eval_batch_size, max_prompt_length=cfg.max_prompt_length,
                               generator=_step_generator(cfg.seed, 0, 2))  # fixed: the same noise at every evaluation
    responses = samples.responses
    kls = [kl for r in samples.rollouts for kl in sequence_kl(None, ref, r, temperature=cfg.temperature).tolist()]
    scores = call_scorer(scorer, prompts, responses, "reward_model")
    n = max(len(prompts), 1)
    metrics = {"eval/score": sum(scores) / n, "eval/kl": sum(kls) / n, "eval/response_length": sum(samples.lengths) / n,
               "eval/eos_fraction": sum(samples.ended) / n}
    golds = None
    if gold is not None:
        golds = call_scorer(gold, prompts, responses, "gold_judge")
        metrics["eval/gold_score"] = sum(golds) / n
    if grammar is not None:
        metrics["eval/grammatical"] = float(grammar(prompts, responses))
    if out_file is not None:
        from rl_core.infra.runs import atomic_write_text

        rows = [{"prompt": p, "response": y, "score": s, "kl": kl, **({"gold": g} if golds else {})}
                for p, y, s, kl, g in zip(prompts, responses, scores, kls, golds or [None] * len(prompts))]
        atomic_write_text(out_file, "".join(json.dumps(row) + "\n" for row in rows))
    return metrics
