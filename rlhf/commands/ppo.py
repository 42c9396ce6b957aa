"""RLHF with PPO -- and the critic-free variants RLOO, GRPO and REINFORCE -- on the shared RL core.

A language model writing a response is an agent in an MDP: the state is the prompt plus the tokens so far, the
action the next token; the reward is a per-token KL penalty towards a frozen reference plus a sequence score on
the last token (Ziegler et al. 2019; Stiennon et al. 2020; Ouyang et al. 2022). Every
piece of RL math comes from :mod:`rl_core` -- this module only moves tensors between the models and the core.

One training step (``train_ppo``, phases numbered in the code, each a function of this module)::

    # 1. generate          batch_size prompts x num_samples_per_prompt responses, KV-cache sampler (rlhf.sampling)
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
* ``reinforce``: REINFORCE with baseline (Williams 1992, eq. 11's reinforcement baseline): per-token
  reward-to-go of the shaped rewards minus a baseline -- the batch's mean return (``batch_mean``) or a moving
  average of it over steps (``moving_average``, Williams' running average); plain policy-gradient loss, one epoch.

Several rewards: ``extra_rewards`` adds reward-model directories or ``module:function`` scorers beside
``reward_model`` (e.g. ``rlhf.rewards:response_words`` with a negative weight: a length penalty); every reward
scores every response, each one's mean is logged as ``rewards/<name>/mean``, and
:func:`rl_core.advantages.combine_rewards` makes one score of them with ``reward_weights``, summing the raw
rewards (``sum_then_normalize``, TRL's default: the algorithm's own baseline and scaling come after) or each
standardised first (``normalize_then_sum``: per prompt group for rloo/grpo, over the batch for ppo/reinforce).
GRPO's TRL flags: ``scale_rewards`` (group | batch | none, :func:`rl_core.advantages.scaled_group_advantages`),
``loss_aggregation`` (dapo | bnpo | grpo | dr_grpo, :func:`rl_core.losses.aggregate_token_loss`; it applies to
every algorithm's clipped loss) and ``clip_eps_high``; the KL-in-the-loss term is k3 times the ratio
(``rl_core.ppo.ppo_update``'s ``ref_kl_importance_correction``, docs/kl.md).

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

from rl_core.advantages import (
    REWARD_AGGREGATIONS,
    REWARD_SCALINGS,
    combine_rewards,
    gae,
    group_advantages,
    leave_one_out_advantages,
    reward_to_go,
    scaled_group_advantages,
)
from rl_core.infra.config import UserError, check, check_positive, check_range, option, paired_default
from rl_core.infra.guard import NonFiniteGuard, guarded_clip_grad_norm
from rl_core.infra.runs import atomic_write_text
from rl_core.kl import AdaptiveKLController, FixedKLController, kl_shaped_rewards
from rl_core.losses import GRPO_LOSS_TYPES
from rl_core.masked import masked_mean, masked_whiten
from rl_core.ppo import ppo_update
from rlhf.adapters import (BASE_MODEL_DIR, AdapterDisabled, base_dtype, checkpointing_mode, prepare_for_training,
                           starting_model)
from rlhf.chat import stop_token_ids
from rlhf.engine import Run, TrainConfig, start_run
from rlhf.fast_forward import classifier_scores
from rlhf.models import (FROZEN_DTYPE_HELP, FrozenDtype, count_parameters, disable_dropout, load_causal_lm,
                         load_frozen_lm, load_reward_model, load_tokenizer, save_model_atomic)
from rlhf.rollout import Rollout, decode_responses
from rlhf.sampling import SamplingConfig, load_prompts, sample_batch, sample_responses, sampling_option, sequence_kl
from rlhf.scorers import Scorer, call_scorer, is_function_ref, load_function, load_scorers, score_each
from rlhf.sequence import (
    gather_token_logprobs,
    is_stop_token,
    last_token_index,
    position_ids_from_mask,
    response_logits,
    token_entropy,
)

__all__ = ["PPOConfig", "train_ppo", "evaluate_policy", "load_prompts", "ValueModel", "PolicyAndCritic"]

Algo = Literal["ppo", "rloo", "grpo", "reinforce"]
Critic = Literal["reward_model", "value_head"]
STEP_SEED = 1_000_003


# ----------------------------------------------------------------------------- config
@dataclass
class PPOConfig(SamplingConfig, TrainConfig):
    """``rlhf ppo``: RL fine-tuning of a causal LM against a reward model or function."""

    output_dir: str = option("runs/sentiment/ppo", "directory for checkpoints, metrics, models and summary.json")
    # models
    model: str = option("runs/sentiment/sft", "policy initialisation (the SFT model): a local directory or hub id")
    ref_model: str | None = option(None, "frozen reference model of the KL penalty (null = model)")
    ref_dtype: FrozenDtype = option("fp32", FROZEN_DTYPE_HELP)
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
    # sampling (the rest of the section: rlhf.sampling.SamplingConfig)
    max_new_tokens: int = sampling_option("max_new_tokens", 24)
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
    kl_coef: float = option(0.05, "coefficient of the KL penalty towards the reference (the initial value when "
                            "adaptive_kl)")
    kl_estimator: Literal["k1", "k3"] = option("k1", "per-token KL estimator in the reward: k1 (log-ratio) or k3")
    adaptive_kl: bool = option(False, "adapt kl_coef towards kl_target (Ziegler et al. 2019)")
    kl_target: float = option(6.0, "adaptive KL: target mean sequence KL (nats)")
    kl_horizon: float = option(10000.0, "adaptive KL: horizon in responses")
    missing_eos_penalty: float | None = option(None, "subtract this from the score of a response that never "
                                               "emitted EOS (TRL's missing_eos_penalty; null = off)")
    whiten_rewards: bool = option(False, "whiten the shaped per-token rewards (masked, mean kept; TRL's "
                                  "whiten_rewards)")
    grpo_kl: Literal["loss", "reward"] = option("loss", "grpo: KL as a k3 penalty in the loss (TRL) or in the reward")
    grpo_scale_std: bool = option(True, "grpo: divide group-centred scores by the group std (false: Dr. GRPO, "
                                  "the same as scale_rewards: none)")
    scale_rewards: Literal["group", "batch", "none"] = option(
        "group", "grpo: scale the group-centred scores by the group's std, the whole batch's std, or not at all "
                 "(TRL's scale_rewards; none is Dr. GRPO)")
    loss_aggregation: Literal["dapo", "bnpo", "grpo", "dr_grpo"] = option(
        "dapo", "how a minibatch's per-token clipped loss is reduced (TRL's GRPO loss_type): dapo/bnpo token mean, "
                "grpo mean of per-sequence means, dr_grpo sum / (rows * max_new_tokens)")
    clip_eps_high: float | None = option(None, "upper ratio clip 1 + clip_eps_high (DAPO's clip-higher; null = "
                                         "clip_eps)")
    extra_rewards: list[str] = option([], "further rewards beside reward_model: reward-model directories or "
                                      "'module:function' scorers (e.g. rlhf.rewards:response_words), each logged as "
                                      "rewards/<name>/mean")
    reward_weights: list[float] = option([], "one weight per reward, reward_model first (empty = all 1)")
    reward_aggregation: Literal["sum_then_normalize", "normalize_then_sum"] = option(
        "sum_then_normalize", "several rewards: the weighted sum of the raw rewards, or of each standardised first "
                              "(per prompt group for rloo/grpo, over the batch for ppo/reinforce)")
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
        super().__post_init__()  # the sampling section's rules and the engine's
        check_positive(self, "max_prompt_length", "num_samples_per_prompt", "ppo_epochs",
                       "minibatch_size", "eval_batch_size", "reward_batch_size", "kl_target", "kl_horizon")
        check_positive(self, "num_eval_prompts", "kl_coef", "vf_coef", "ent_coef", allow_zero=True)
        # the trained log-probs are of logits / temperature: greedy decoding has none
        check(self.temperature > 0, f"temperature must be > 0, got {self.temperature!r}")
        check_range(self, "gamma", 0.0, 1.0)
        check_range(self, "lam", 0.0, 1.0)
        check_range(self, "baseline_decay", 0.0, 1.0)
        check(self.clip_eps > 0, f"clip_eps must be > 0, got {self.clip_eps!r}")
        check(self.value_clip_eps is None or self.value_clip_eps > 0, "value_clip_eps must be > 0 or null")
        check(self.target_kl is None or self.target_kl > 0, "target_kl must be > 0 or null")
        check(self.micro_batch_size is None or self.micro_batch_size > 0, "micro_batch_size must be > 0 or null")
        check(bool(self.model.strip()), "model must name the policy's starting model")
        check(bool(self.reward_model.strip()), "reward_model must name a reward-model directory or 'module:function'")
        check(not self.reward_weights or len(self.reward_weights) == 1 + len(self.extra_rewards),
              f"reward_weights needs one weight per reward (reward_model + {len(self.extra_rewards)} extra_rewards = "
              f"{1 + len(self.extra_rewards)}), got {len(self.reward_weights)}")
        check(self.clip_eps_high is None or self.clip_eps_high > 0, "clip_eps_high must be > 0 or null")
        for name, allowed in (("loss_aggregation", GRPO_LOSS_TYPES), ("scale_rewards", REWARD_SCALINGS),
                              ("reward_aggregation", REWARD_AGGREGATIONS)):
            check(getattr(self, name) in allowed,
                  f"{name} must be one of {'|'.join(allowed)}, got {getattr(self, name)!r}")
        if self.reward_aggregation == "normalize_then_sum" and self.algo not in ("rloo", "grpo"):
            check(self.rollout_prompts >= 2, "normalize_then_sum standardises over the batch: it needs >= 2 responses")
        if self.algo in ("rloo", "grpo"):
            check(self.num_samples_per_prompt >= 2,
                  f"algo {self.algo} compares the k samples of a prompt: num_samples_per_prompt must be >= 2, "
                  f"got {self.num_samples_per_prompt}")
        if self.algo == "reinforce":
            check(self.ppo_epochs == 1, "algo reinforce is on-policy (no ratio correction): set ppo_epochs: 1")
        if self.algo == "ppo" and self.critic == "reward_model":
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

    @property
    def ref_kl_in_loss(self) -> bool:
        """GRPO's default: the KL to the reference is a loss term (TRL's beta), not part of the reward."""
        return self.algo == "grpo" and self.grpo_kl == "loss"


# ----------------------------------------------------------------------------- models
class ValueModel(torch.nn.Module):
    """Per-token values from a sequence-classification model (a reward model): its backbone's hidden state at
    EVERY position through its score head, ``[B, T]`` (a reward model reads only the last real position)."""

    def __init__(self, model: torch.nn.Module):
        super().__init__()
        if not hasattr(model, "score") or not hasattr(model, model.base_model_prefix):
            raise UserError(f"critic: {type(model).__name__} has no backbone + 'score' head to read values from")
        self.model = model

    def forward(self, input_ids: torch.Tensor, attention_mask: torch.Tensor, last: int | None = None
                ) -> torch.Tensor:
        """Values ``[B, T]``, or with ``last`` at the last ``last`` positions only, ``[B, last]`` (the lean
        forward's read rows where it runs: its last layer and score head there alone)."""
        position_ids = position_ids_from_mask(attention_mask)
        if last is not None:
            B, T = input_ids.shape
            at = torch.arange(T - last, T, device=input_ids.device).expand(B, -1)
            scores = classifier_scores(self.model, input_ids, attention_mask, position_ids, index=at)
            if scores is not None:
                return scores.squeeze(-1).float()
        backbone = getattr(self.model, self.model.base_model_prefix)
        hidden = backbone(input_ids=input_ids, attention_mask=attention_mask, position_ids=position_ids,
                          use_cache=False).last_hidden_state
        return self.model.score(hidden if last is None else hidden[:, -last:]).squeeze(-1).float()


class PolicyAndCritic(torch.nn.Module):
    """Everything that is trained, as one module (one optimizer, one ``accelerate.prepare``): the policy LM and,
    for ppo, a critic -- a separate :class:`ValueModel` or a linear ``value_head`` on the policy trunk."""

    def __init__(self, policy: torch.nn.Module, critic: ValueModel | None = None, value_head: bool = False):
        super().__init__()
        self.policy = policy
        self.critic = critic
        # FSDP's transformer-based auto wrap shards the blocks the wrapped models name (LlamaDecoderLayer, ...)
        self._no_split_modules = sorted({name for m in (policy, critic.model if critic is not None else None)
                                         if m is not None for name in getattr(m, "_no_split_modules", None) or []})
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

    def forward(self, input_ids: torch.Tensor, attention_mask: torch.Tensor, prompt_length: int | None = None
                ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``(logits [B, T, V], values [B, T] or None)`` with explicit position ids (padding-side independent).
        With ``prompt_length`` P (a rollout of left-padded prompts) both at positions ``P - 1 .. T - 1`` only,
        ``[B, T - P + 1, ...]``: what the update reads, computed there alone (:func:`rlhf.sequence.response_logits`,
        the critic's read rows). Why: the full forward's LM head and last layer at the prompt positions were
        thrown away at every minibatch of every PPO epoch."""
        if prompt_length is not None and self.value_head is None:
            logits = response_logits(self.policy, input_ids, attention_mask, prompt_length)
            values = self.critic(input_ids, attention_mask, last=logits.shape[1]) if self.critic is not None else None
            return logits, values
        out = self.policy(input_ids=input_ids, attention_mask=attention_mask,
                          position_ids=position_ids_from_mask(attention_mask), use_cache=False,
                          output_hidden_states=self.value_head is not None)
        logits, values = out.logits, None
        if self.value_head is not None:
            values = self.value_head(out.hidden_states[-1]).squeeze(-1).float()
        elif self.critic is not None:
            values = self.critic(input_ids, attention_mask)
        if prompt_length is not None:
            logits, values = logits[:, prompt_length - 1:], None if values is None else values[:, prompt_length - 1:]
        return logits, values


def load_models(cfg: PPOConfig, device: Any, out_dir: Path | None = None, write: bool = True, sharded: bool = False
                ) -> tuple[Any, PolicyAndCritic, torch.nn.Module]:
    """``(tokenizer, model, ref)``: the tokenizer (left padding), the trained :class:`PolicyAndCritic` (the policy
    and, for ppo, its critic; in eval mode: no dropout anywhere in RL, so rollout, old and new log-probs come from
    one function) and the frozen reference on ``device``. With LoRA (``cfg.peft``) the policy gets an adapter and
    the reference is the policy with the adapter disabled (no second copy), and the critic is its own adapter on
    the reward model; ``out_dir`` holds a merged starting model when ``model`` is an adapter directory."""
    out = Path(out_dir or cfg.output_dir)
    tokenizer = load_tokenizer(cfg.model, padding_side="left")
    policy = load_causal_lm(cfg.model, tokenizer)
    policy = starting_model(policy, cfg.model, cfg.peft, out / BASE_MODEL_DIR, tokenizer, write=write)
    frozen = base_dtype(cfg.peft, cfg.precision, sharded)
    policy = prepare_for_training(policy, cfg.peft, gradient_checkpointing=cfg.gradient_checkpointing,
                                  base_dtype=frozen)
    if cfg.peft.enabled and not cfg.ref_model:
        ref = AdapterDisabled(policy)
    else:
        ref = load_frozen_lm(cfg.ref_model or cfg.model, tokenizer, cfg.ref_dtype, device)
    critic = None
    if cfg.algo == "ppo" and cfg.critic == "reward_model":
        critic_init = cfg.critic_model or cfg.reward_model
        value_model = load_reward_model(critic_init, tokenizer)
        value_model = starting_model(value_model, critic_init, cfg.peft, out / "critic_base", tokenizer, write=write)
        saved = prepare_for_training(value_model, cfg.peft, gradient_checkpointing=cfg.gradient_checkpointing,
                                     task_type="SEQ_CLS", base_dtype=frozen)
        critic = ValueModel(value_model)  # the module tree the adapter (if any) was injected into
        object.__setattr__(critic, "saved", saved)  # what critic/ is saved from: the adapter, or the model
    model = PolicyAndCritic(policy, critic, value_head=cfg.algo == "ppo" and cfg.critic == "value_head")
    model.eval()
    if cfg.gradient_checkpointing:  # the update runs in train mode (checkpointing_mode): dropout must be 0 there
        disable_dropout(model)
    return tokenizer, model, ref


def _step_generator(seed: int, step: int, stream: int, rank: int = 0) -> torch.Generator:
    """RNG for one step's sampling (stream 0), minibatch order (1) or evaluation (2): a function of
    (seed, step) only, so a resumed run draws exactly what the uninterrupted run drew. ``rank`` (the
    process index under data parallelism) gives each process its own sampling noise for its own prompts;
    process 0 draws what a single process draws."""
    return torch.Generator().manual_seed((seed * STEP_SEED + step) * 3 + stream + rank * 2 ** 40)


# ----------------------------------------------------------------------------- the phases of one step
def generate(policy: torch.nn.Module, tokenizer: Any, prompts: list[str], cfg: PPOConfig,
             generator: torch.Generator, device: Any) -> tuple[Rollout, list[str]]:
    """1. ``(rollout, responses)``: KV-cache sampling from the current policy; masks end at each row's first EOS."""
    rollout = sample_batch(policy, tokenizer, prompts, **cfg.sampling_kwargs(), generator=generator,
                           max_prompt_length=cfg.max_prompt_length, device=device)
    return rollout, decode_responses(tokenizer, rollout)


def score(scorers: list[tuple[str, Scorer]], prompts: list[str], responses: list[str], rollout: Rollout,
          eos_id: list[int], cfg: PPOConfig, device: Any) -> tuple[torch.Tensor, dict[str, float]]:
    """2. ``([N] scores, means)``: the rewards of the decoded pairs, minus ``missing_eos_penalty`` where a response
    never ended. With ``extra_rewards``, every reward scores every pair (``rewards/<name>/mean`` in ``means``)
    and :func:`rl_core.advantages.combine_rewards` makes one score of them (weights, ``reward_aggregation``)."""
    per_reward = score_each(scorers, prompts, responses).to(device)
    if len(scorers) == 1:
        scores, means = per_reward[:, 0], {}
    else:
        group = cfg.num_samples_per_prompt if cfg.algo in ("rloo", "grpo") else None
        scores = combine_rewards(per_reward, cfg.reward_weights or None, cfg.reward_aggregation, group_size=group)
        means = {f"rewards/{name}/mean": float(per_reward[:, j].mean()) for j, (name, _) in enumerate(scorers)}
    if cfg.missing_eos_penalty is not None:
        scores = torch.where(rollout.ended_with_eos(eos_id), scores, scores - cfg.missing_eos_penalty)
    return scores, means


@torch.no_grad()
def reference_logprobs(ref: torch.nn.Module, trained: PolicyAndCritic, rollout: Rollout, temperature: float
                       ) -> tuple[torch.Tensor, torch.Tensor | None]:
    """3. ``(ref_logprobs [N, L], old_values [N, L] or None)``: the frozen reference's log-probs of the sampled
    tokens at the sampling temperature, and the critic's values V(prompt + y_<t); the old log-probs are the
    sampler's own (equal to a fresh forward's)."""
    P, input_ids, attention_mask, mask = rollout.prompt_length, rollout.input_ids, rollout.attention_mask, \
        rollout.token_mask
    ref_logits = response_logits(ref, input_ids, attention_mask, P) / temperature
    ref_logprobs = gather_token_logprobs(ref_logits, input_ids[:, P - 1:]) * mask
    old_values = None
    if trained.has_values:
        old_values = trained(input_ids, attention_mask, prompt_length=P)[1][:, :-1] * mask
    return ref_logprobs, old_values


def shaped_rewards(scores: torch.Tensor, rollout: Rollout, ref_logprobs: torch.Tensor, kl_coef: float,
                   cfg: PPOConfig, all_reduce: Any = None) -> tuple[torch.Tensor, dict[str, float]]:
    """4. ``(rewards [N, L], stats)``: -kl_coef * KL_t on every response token, + the score on the last one
    (:func:`rl_core.kl.kl_shaped_rewards`); whitened (mean kept) with ``whiten_rewards``, over every process's
    rollout with ``all_reduce`` (a sum over processes)."""
    mask = rollout.token_mask
    rewards, shaped = kl_shaped_rewards(scores, rollout.logprobs, ref_logprobs, mask, kl_coef, cfg.kl_estimator)
    if cfg.whiten_rewards:
        rewards = masked_whiten(rewards, mask, shift_mean=False, all_reduce=all_reduce)
    return rewards, shaped


def ppo_advantages(rewards: torch.Tensor, old_values: torch.Tensor, mask: torch.Tensor, cfg: PPOConfig,
                   all_reduce: Any = None) -> dict[str, torch.Tensor]:
    """5 (ppo). GAE (Schulman et al. 2016, eq. 16) over the response tokens; the episode ends at the last response
    token: V after it is 0 (terminated, no bootstrap). Whitened over the batch (masked) with ``whiten_advantages``:
    with ``all_reduce`` (a sum over processes) over the whole batch of every process, as one process would."""
    last = torch.arange(mask.shape[1], device=mask.device) == last_token_index(mask).unsqueeze(-1)
    next_values = torch.cat([old_values[:, 1:], torch.zeros_like(old_values[:, :1])], dim=1)
    advantages, returns = gae(rewards, old_values, next_values, last, last, cfg.gamma, cfg.lam, mask)
    if cfg.whiten_advantages:
        advantages = masked_whiten(advantages, mask, all_reduce=all_reduce)
    return {"advantages": advantages, "returns": returns, "old_values": old_values}


def rloo_advantages(rewards: torch.Tensor, k: int) -> dict[str, torch.Tensor]:
    """5 (rloo). The sequence reward ``score - kl_coef * sum_t KL_t`` minus the mean of the prompt's other k - 1
    samples' (Ahmadian et al. 2024, eq. 6), one value per response."""
    return {"advantages": leave_one_out_advantages(rewards.sum(-1), k)}


def grpo_advantages(scores: torch.Tensor, rewards: torch.Tensor, ref_logprobs: torch.Tensor, k: int,
                    cfg: PPOConfig) -> dict[str, torch.Tensor]:
    """5 (grpo). (score - group mean) / group std (Shao et al. 2024, eq. 3's A-hat), of the raw scores when the KL
    is a loss term (then the reference log-probs ride along for ppo_update) or of the KL-shaped sequence reward."""
    group_scores = scores if cfg.ref_kl_in_loss else rewards.sum(-1)
    if cfg.scale_rewards == "group" or not cfg.grpo_scale_std:  # GRPO's group std, or Dr. GRPO's none
        out = {"advantages": group_advantages(group_scores, k, normalize_std=cfg.grpo_scale_std)}
    else:  # TRL's other scale_rewards: the batch's std, or none
        out = {"advantages": scaled_group_advantages(group_scores, k, cfg.scale_rewards)}
    if cfg.ref_kl_in_loss:
        out["ref_logprobs"] = ref_logprobs
    return out


def reinforce_advantages(run: Run, rewards: torch.Tensor, mask: torch.Tensor, cfg: PPOConfig
                         ) -> dict[str, torch.Tensor]:
    """5 (reinforce). G_t - b: the reward-to-go G_t minus a baseline b on the sequence return G_0 -- this batch's
    mean over every process's rollout, or a moving average of past batches' (this batch enters after use: no
    self-bias; kept in ``run.extra_state``, so a resumed run continues it)."""
    returns = reward_to_go(rewards, cfg.gamma) * mask
    batch_return = run.mean_over_processes(float(returns[:, 0].mean()))
    if cfg.reinforce_baseline == "batch_mean":
        baseline = batch_return
    else:
        baseline = float(run.extra_state.get("baseline", batch_return))
        run.extra_state["baseline"] = cfg.baseline_decay * baseline + (1 - cfg.baseline_decay) * batch_return
    return {"advantages": (returns - baseline) * mask}


def advantages_for(run: Run, cfg: PPOConfig, scores: torch.Tensor, rewards: torch.Tensor,
                   ref_logprobs: torch.Tensor, old_values: torch.Tensor | None, mask: torch.Tensor
                   ) -> dict[str, torch.Tensor]:
    """5. The algorithm's advantages (and what its update needs besides), as entries of the update batch."""
    k = cfg.num_samples_per_prompt
    if cfg.algo == "ppo":
        return ppo_advantages(rewards, old_values, mask, cfg, all_reduce=run.sum_over_processes)
    if cfg.algo == "rloo":
        return rloo_advantages(rewards, k)
    if cfg.algo == "grpo":
        return grpo_advantages(scores, rewards, ref_logprobs, k, cfg)
    return reinforce_advantages(run, rewards, mask, cfg)


def update(model: torch.nn.Module, trained: PolicyAndCritic, batch: dict[str, torch.Tensor], prompt_length: int,
           optimizer: Any, cfg: PPOConfig, kl_coef: float, generator: torch.Generator, run: Run,
           clip_grad_norm: Any) -> dict[str, float]:
    """6. ``ppo_epochs`` passes of minibatch steps (:func:`rl_core.ppo.ppo_update`), re-evaluating each minibatch
    under the current policy (+ critic)."""
    P, T = prompt_length, cfg.temperature

    def evaluate(mb: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        # the response positions only (and their next-token targets)
        logits, values = model(mb["input_ids"], mb["attention_mask"], prompt_length=P)
        logits = logits / T
        logprobs = gather_token_logprobs(logits, mb["input_ids"][:, P - 1:])
        entropy = token_entropy(logits if cfg.ent_coef else logits.detach())  # in the loss only via ent_coef
        return logprobs, entropy, None if values is None else values[:, :-1]

    # gradient checkpointing acts only in train mode (transformers checks module.training); dropout is 0 then
    with checkpointing_mode(model, cfg.gradient_checkpointing):
        return ppo_update(
            evaluate, batch, optimizer, [p for p in model.parameters() if p.requires_grad],
            n_epochs=cfg.ppo_epochs, minibatch_size=cfg.minibatch_size, micro_batch_size=cfg.micro_batch_size,
            clip_eps=cfg.clip_eps, vf_coef=cfg.vf_coef, ent_coef=cfg.ent_coef,
            max_grad_norm=cfg.max_grad_norm or None, target_kl=cfg.target_kl,
            value_clip_eps=cfg.value_clip_eps if trained.has_values else None,
            loss_kind=cfg.loss_kind, ref_kl_coef=kl_coef if cfg.ref_kl_in_loss else 0.0,
            loss_aggregation=cfg.loss_aggregation, clip_eps_high=cfg.clip_eps_high,
            max_completion_length=cfg.max_new_tokens,
            generator=generator, backward=run.accelerator.backward,
            clip_grad_norm=clip_grad_norm, reduce_stat=run.mean_over_processes, reduce_count=run.mean_over_processes)


def step_metrics(scores: torch.Tensor, shaped: dict[str, float], rollout: Rollout, batch: dict[str, torch.Tensor],
                 up: dict[str, float], has_values: bool, kl_coef: float, eos_id: list[int], optimizer: Any,
                 skipped: int) -> dict[str, float]:
    """7. The step's training metrics, TRL's names (see the module docstring; the ``time/*`` ones are added by
    the loop)."""
    mask, old_logprobs = rollout.token_mask, rollout.logprobs
    critic_metrics = {"loss/value": up["value_loss"], "val/clipfrac": up.get("value_clipfrac", 0.0),
                      "val/explained_variance": up["explained_variance"]} if has_values else {}
    return {
        "objective/kl": shaped["kl"],
        "objective/scores": float(scores.mean()),
        "objective/non_score_reward": shaped["non_score_reward"],
        "objective/rlhf_reward": shaped["scores"] + shaped["non_score_reward"],
        "objective/entropy": float((-old_logprobs * mask).sum(-1).mean()),
        "objective/kl_coef": kl_coef,
        "policy/approxkl": up["approx_kl"],
        "policy/clipfrac": up.get("clipfrac", 0.0),
        "policy/entropy": up["entropy"],
        "loss/policy": up["policy_loss"],
        **critic_metrics,
        "val/ratio": up["ratio"],
        "val/num_eos_tokens": float(is_stop_token(rollout.response_ids, eos_id).sum()),
        "val/response_length": float(mask.sum(-1).mean()),
        "val/advantages_mean": float(masked_mean(batch["advantages"], mask if batch["advantages"].dim() == 2
                                                 else None)),
        "train/loss": up["loss"],
        "train/grad_norm": up["grad_norm"],
        "train/learning_rate": float(optimizer.param_groups[0]["lr"]),
        "train/early_stopped": up["early_stopped"],
        "train/skipped_minibatches": float(skipped),
    }


# ----------------------------------------------------------------------------- the stage
def train_ppo(cfg: PPOConfig, resume: bool = False) -> dict[str, Any]:
    """RL fine-tuning of ``cfg.model`` (see the module docstring); returns the summary (also summary.json)."""
    # 0. run context, models, scorers, prompts, optimiser; --resume restores weights/optimiser/position
    run = start_run(cfg, stage=cfg.algo, resume=resume)
    run.require_full_weights("sampling rollouts (each process generates for its own prompts)", gathered=True)
    device = run.accelerator.device
    scorers = load_scorers([cfg.reward_model, *cfg.extra_rewards], device=device, batch_size=cfg.reward_batch_size,
                           what=["reward_model"] + ["extra_rewards"] * len(cfg.extra_rewards), dtype=cfg.ref_dtype)
    scorer = scorers[0][1]  # held-out evaluation reports the reward model's score (eval/score)
    gold = load_function(cfg.gold_judge, "gold_judge") if cfg.gold_judge else None
    grammar = load_function(cfg.grammar_check, "grammar_check") if cfg.grammar_check else None
    tokenizer, model, ref = load_models(cfg, device, run.out, write=run.is_main, sharded=run.sharded)
    eos_id = stop_token_ids(tokenizer)  # EOS and the chat template's end of turn: a response ends at either
    train_prompts = load_prompts(cfg.train_prompts, tokenizer, split=cfg.train_split, skip_invalid=cfg.skip_invalid)
    test_file = paired_default(cfg, "test_prompts", "train_prompts")  # the task's test prompts only with its train ones
    test_prompts = (load_prompts(test_file, tokenizer, split=cfg.test_split, skip_invalid=cfg.skip_invalid,
                                 max_prompts=cfg.num_eval_prompts) if test_file else [])
    run.print(f"{cfg.algo}: policy {count_parameters(model.policy):,} parameters"
              + (f", critic {count_parameters(model.critic):,}" if model.critic is not None else "")
              + f"; {len(train_prompts)} train prompts, {len(test_prompts)} test prompts")
    prompt_dl = run.dataloader(train_prompts, list, shuffle=True)
    model, optimizer, prompt_dl, _, scheduler = run.setup_training(model, prompt_dl)
    trained = run.unwrap(model)
    kl_ctl = (AdaptiveKLController(cfg.kl_coef, cfg.kl_target, cfg.kl_horizon) if cfg.adaptive_kl
              else FixedKLController(cfg.kl_coef))
    kl_ctl.value = float(run.extra_state.get("kl_coef", kl_ctl.value))
    k, rank = cfg.num_samples_per_prompt, run.accelerator.process_index  # each process rolls out its own prompts
    # the non-finite guard of ppo_update's optimizer steps (rl_core.infra.guard), checkpointed in extra_state
    guard = NonFiniteGuard(cfg.algo, cfg.on_nonfinite, update="minibatch update", warn=run.print)
    guard.skipped = int(run.extra_state.get("skipped_minibatches", 0))
    clip_grad_norm = guarded_clip_grad_norm(guard, run.grad_clipper(model), where=lambda: f"step {run.step + 1}")

    def evaluate() -> dict[str, float]:  # held-out prompts: the gold-score-vs-KL curve, step 0 = the SFT model
        if not test_prompts:
            return {}
        with run.full_weights(model), run.accelerator.autocast():  # FSDP: gathered once, so each process samples alone
            metrics = evaluate_policy(trained.policy, ref, tokenizer, test_prompts, cfg, scorer, gold, grammar,
                                      out_file=run.out / "eval" / f"step-{run.step:07d}.jsonl" if run.is_main else None)
        run.extra_state.setdefault("eval_curve", []).append({"step": run.step, **metrics})
        return metrics

    run.initial_evaluation(evaluate)

    for prompt_groups in run.train_steps(prompt_dl):
        prompts = [p for group in prompt_groups for p in group for _ in range(k)]  # k consecutive copies each
        step = run.step + 1
        t_start, cpu_start = time.perf_counter(), time.process_time()
        # 1. generate: KV-cache sampling from the current policy
        # (every forward of the policy, its reference and critic under the run's autocast: --precision bf16 means
        # bf16 matmuls in the rollout and these passes too, as in the update, so the sampler's log-probs are
        # the update's first ratio denominator in the same precision)
        with run.full_weights(model), run.accelerator.autocast():  # FSDP: gathered once per rollout
            rollout, responses = generate(trained.policy, tokenizer, prompts, cfg,
                                          _step_generator(cfg.seed, step, 0, rank), device)
        t_generated = time.perf_counter()
        # 2. score: reward model / function on the decoded pairs; penalise responses that never ended
        scores, reward_means = score(scorers, prompts, responses, rollout, eos_id, cfg, device)
        # 3. reference logprobs and the critic's old values (old logprobs: the sampler's)
        with run.accelerator.autocast():
            ref_logprobs, old_values = reference_logprobs(ref, trained, rollout, cfg.temperature)
        # 4. KL-shaped rewards: -kl_coef * KL_t on every response token, + score on the last one
        rewards, shaped = shaped_rewards(scores, rollout, ref_logprobs, kl_ctl.value, cfg, run.sum_over_processes)
        # 5. advantages: GAE (ppo), or the critic-free baselines of rloo / grpo / reinforce
        batch = {"input_ids": rollout.input_ids, "attention_mask": rollout.attention_mask,
                 "old_logprobs": rollout.logprobs, "mask": rollout.token_mask,
                 **advantages_for(run, cfg, scores, rewards, ref_logprobs, old_values, rollout.token_mask)}
        # 6. PPO epochs; then the schedule, the KL controller (on the whole all-process rollout) and the step count
        up = update(model, trained, batch, rollout.prompt_length, optimizer, cfg, kl_ctl.value,
                    _step_generator(cfg.seed, step, 1), run, clip_grad_norm)
        scheduler.step()
        kl_ctl.update(run.mean_over_processes(shaped["kl"]), len(prompts) * run.accelerator.num_processes)
        run.advance_step()  # one rollout step done (ppo_update took the optimizer steps): run.step == step
        run.extra_state["kl_coef"] = kl_ctl.value
        run.extra_state["skipped_minibatches"] = guard.skipped
        # 7. log; evaluate and save periodically
        t_end = time.perf_counter()
        run.track({
            **step_metrics(scores, shaped, rollout, batch, up, trained.has_values, kl_ctl.value, eos_id, optimizer,
                           guard.skipped),
            **reward_means,
            "time/rollout_s": t_generated - t_start,
            "time/step_s": t_end - t_start,
            "time/step_cpu_s": time.process_time() - cpu_start,  # CPU seconds: comparable on a shared machine
            "train/tokens_per_second": float(rollout.token_mask.sum()) / max(t_end - t_start, 1e-9),  # response tokens
        })
        if test_prompts and run.due(cfg.eval_every):
            run.log(evaluate())
        if run.due(cfg.save_every):
            # the model dir before the checkpoint: a run killed in between re-saves it on resume
            policy_state = run.full_state_dict(model, prefix="policy.")  # FSDP: gathered (every process)
            if run.is_main:
                save_model_atomic(trained.policy, tokenizer, run.out / "models" / f"step-{run.step:07d}",
                                  state_dict=policy_state)
            run.save_checkpoint()

    # 8. the stage epilogue (final checkpoint, held-out evaluation), the plain HF model directories, summary.json
    final = run.final_evaluation(evaluate)
    critic_state = run.full_state_dict(model, prefix="critic.model.") if trained.critic is not None else None
    if run.is_main and trained.critic is not None:
        save_model_atomic(getattr(trained.critic, "saved", trained.critic.model), tokenizer, run.out / "critic",
                          state_dict=critic_state)
    return run.finish(trained.policy, tokenizer, summarize(cfg, trained, run, final, kl_ctl.value),
                      state_dict=run.full_state_dict(model, prefix="policy."))


def summarize(cfg: PPOConfig, trained: PolicyAndCritic, run: Run, final: dict[str, float], kl_coef: float
              ) -> dict[str, Any]:
    """The stage's part of summary.json: the evaluation curve from the SFT model (step 0) to the final policy."""
    curve = run.extra_state.get("eval_curve", [])
    return {
        "algo": cfg.algo,
        "num_parameters": count_parameters(trained.policy),
        "final_eval": final,
        "initial_eval": curve[0] if curve and curve[0]["step"] == 0 else {},
        "eval_curve": curve,
        "kl_coef": kl_coef,
        "train": run.last_train_metrics,
        "layout": {"final_model": ".", "models": "models/step-NNNNNNN", "checkpoints": "checkpoints/step-NNNNNNN",
                   "eval_samples": "eval/step-NNNNNNN.jsonl",
                   "critic": "critic" if trained.critic is not None else None},
    }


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
    to ``out_file`` when given. Sampling and KL are :mod:`rlhf.sampling`'s (:func:`~rlhf.sampling.sample_responses`,
    :func:`~rlhf.sampling.sequence_kl` with the sampler's own log-probs for pi).
    """
    samples = sample_responses(policy, tokenizer, prompts, **cfg.sampling_kwargs(), batch_size=cfg.eval_batch_size,
                               max_prompt_length=cfg.max_prompt_length,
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
        rows = [{"prompt": p, "response": y, "score": s, "kl": kl, **({"gold": g} if golds else {})}
                for p, y, s, kl, g in zip(prompts, responses, scores, kls, golds or [None] * len(prompts))]
        atomic_write_text(out_file, "".join(json.dumps(row) + "\n" for row in rows))
    return metrics
