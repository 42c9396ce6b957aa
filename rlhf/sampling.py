"""Sampling responses from a policy: the one prompt loader, the one sampling config section, the one sampler.

Every command that samples -- ``ppo`` (rollouts and held-out evaluation), ``evaluate``, ``generate`` and
``preferences`` -- goes through this module, so a prompt file means the same prompts everywhere and a seed the
same samples:

* :func:`load_prompts`: the ``prompt`` field of each row of any :mod:`rlhf.data` source; a chat prompt (a message
  list) is rendered with the tokenizer's chat template and the generation prompt, as SFT renders it (trl's
  ``apply_chat_template``).
* :class:`SamplingConfig`: ``max_new_tokens``, ``temperature``, ``top_k``, ``top_p``, declared and validated
  once; a command's config inherits it (the flags and YAML keys stay top-level: ``--max_new_tokens 8``), and
  :func:`sampling_option` gives a command its own default with the same help.
* :func:`sample_batch` / :func:`sample_responses`: the KV-cache sampler :func:`rlhf.rollout.sample` on encoded,
  left-padded prompts (:func:`rlhf.rollout.encode_prompts`), one seeded ``torch.Generator`` for a whole run of
  batches. ``temperature: 0`` is greedy decoding.
* :func:`sequence_kl`: the summed per-token log-ratio of a sampled response, the Monte-Carlo estimate of
  KL(pi || ref) evaluation and PPO report.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import torch

from rl_core.infra.config import UserError, check, option
from rlhf.chat import stop_token_ids
from rlhf.data import DataError, is_conversational_value, load_rows
from rlhf.models import model_max_length
from rlhf.rollout import Rollout, decode_responses, encode_prompts, sample
from rlhf.sequence import forward_logits, gather_token_logprobs, shift_mask

__all__ = ["SamplingConfig", "sampling_option", "load_prompts", "render_prompt", "Samples", "sample_batch",
           "sample_responses", "sequence_kl"]

SAMPLING_HELP = {
    "max_new_tokens": "most tokens sampled per response",
    "temperature": "sampling temperature (0 = greedy decoding; 1 with top_k 0 and top_p 1 samples the model's own "
                   "distribution)",
    "top_k": "sample from the k most likely tokens only (0 = off)",
    "top_p": "nucleus sampling: the smallest set of tokens with this probability mass (1 = off)",
}


def sampling_option(name: str, default: Any) -> Any:
    """A :class:`SamplingConfig` field with another default (its help stays the one written here)."""
    return option(default, SAMPLING_HELP[name])


@dataclass
class SamplingConfig:
    """The sampling section every sampling command's config inherits (see the module docstring)."""

    max_new_tokens: int = sampling_option("max_new_tokens", 32)
    temperature: float = sampling_option("temperature", 1.0)
    top_k: int = sampling_option("top_k", 0)
    top_p: float = sampling_option("top_p", 1.0)

    def __post_init__(self) -> None:
        check(self.max_new_tokens > 0, f"max_new_tokens must be > 0, got {self.max_new_tokens!r}")
        check(self.temperature >= 0, f"temperature must be >= 0 (0 = greedy), got {self.temperature!r}")
        check(self.top_k >= 0, f"top_k must be >= 0, got {self.top_k!r}")
        check(0.0 < self.top_p <= 1.0, f"top_p must be in (0, 1], got {self.top_p!r}")
        parent = getattr(super(), "__post_init__", None)  # the other bases of a command's config validate too
        if parent is not None:
            parent()

    def sampling_kwargs(self) -> dict[str, Any]:
        """The section as keyword arguments of :func:`sample_batch` / :func:`sample_responses`."""
        return {"max_new_tokens": self.max_new_tokens, "temperature": self.temperature, "top_k": self.top_k,
                "top_p": self.top_p}

    @property
    def exact_sampling(self) -> bool:
        """Whether samples come from the model's own distribution (a KL estimate from them is unbiased)."""
        return self.temperature == 1.0 and self.top_k == 0 and self.top_p == 1.0


# ----------------------------------------------------------------------------- prompts
def render_prompt(prompt: Any, tokenizer: Any) -> str:
    """A prompt as the text the policy continues: a string as it is; a message list through the chat template
    with the generation prompt (trl's ``apply_chat_template``, the rendering SFT trains on)."""
    if is_conversational_value(prompt):
        from trl.data_utils import apply_chat_template  # heavy import: only for chat prompts

        return apply_chat_template({"prompt": prompt}, tokenizer)["prompt"]
    return prompt


def load_prompts(source: str, tokenizer: Any, *, split: str = "train", skip_invalid: bool = False,
                 max_prompts: int = 0, what: str = "prompts") -> list[str]:
    """The prompts of a ``{"prompt"}`` source (text or chat messages, rendered by :func:`render_prompt`), the
    first ``max_prompts`` of them (0 = all). ``what`` names the config field in the error for an empty source."""
    if not source:
        raise UserError(f"{what}: give a prompt file (jsonl/json/csv/parquet/save_to_disk with a 'prompt' field)")
    rows = load_rows(source, fields={"prompt": "text_or_messages"}, split=split, skip_invalid=skip_invalid)
    prompts = []
    for row, where in zip(rows.rows, rows.where):
        try:
            prompts.append(render_prompt(row["prompt"], tokenizer))
        except Exception as e:  # the chat template is the user's code: whatever it raises names the row
            if skip_invalid:
                continue
            raise DataError(f"{where}: field 'prompt': the chat template refuses it "
                            f"({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})") from None
    if not prompts:
        raise DataError(f"{source}: no prompt the chat template can render")
    return prompts[:max_prompts] if max_prompts else prompts


# ----------------------------------------------------------------------------- the sampler
_WARNED: list[int] = []  # the position-limit warning is given once per process


@torch.no_grad()
def sample_batch(model: Any, tokenizer: Any, prompts: Sequence[str], *, max_new_tokens: int,
                 temperature: float = 1.0, top_k: int = 0, top_p: float = 1.0, generator: torch.Generator | None = None,
                 max_prompt_length: int | None = None, device: Any = None) -> Rollout:
    """One batch of responses, one per prompt, from the KV-cache sampler (``temperature`` 0: greedy)."""
    # a prompt and its response must fit the model's positions (beyond them: an IndexError deep in the model):
    # longer prompts keep their last tokens, with a warning; a max_new_tokens that leaves no room is refused
    limit = model_max_length(model, tokenizer)
    room = limit - max_new_tokens
    if room < 1:
        raise UserError(f"max_new_tokens {max_new_tokens} leaves no room for a prompt: the model takes {limit} "
                        "positions in all; lower max_new_tokens")
    cut = room if max_prompt_length is None else min(max_prompt_length, room)
    ids, attn, n_cut = encode_prompts(tokenizer, list(prompts), max_prompt_length=cut, device=device)
    if n_cut and cut == room and (max_prompt_length is None or room < max_prompt_length) and not _WARNED:
        _WARNED.append(room)
        print(f"warning: prompts longer than {room} tokens keep their last {room}: the model takes {limit} positions "
              f"and max_new_tokens is {max_new_tokens}", file=sys.stderr, flush=True)
    greedy = temperature == 0
    return sample(model, ids, attn, max_new_tokens=max_new_tokens, eos_token_id=stop_token_ids(tokenizer),
                  pad_token_id=tokenizer.pad_token_id, temperature=1.0 if greedy else temperature, top_k=top_k,
                  top_p=top_p, do_sample=not greedy, generator=generator)


@dataclass
class Samples:
    """Sampled responses of one model: the texts, per-response facts, and the rollouts (for log-probs)."""

    prompts: list[str]  # one per response, in order
    responses: list[str]
    lengths: list[int]  # response tokens, EOS included
    ended: list[bool]  # ended with EOS
    rollouts: list[Rollout] = field(repr=False)  # one per batch, in order


def sample_responses(model: Any, tokenizer: Any, prompts: Sequence[str], *, max_new_tokens: int,
                     temperature: float = 1.0, top_k: int = 0, top_p: float = 1.0, batch_size: int = 64,
                     seed: int = 0, max_prompt_length: int | None = None,
                     generator: torch.Generator | None = None) -> Samples:
    """One response per prompt (repeat a prompt for more), in batches of ``batch_size``, from ONE generator seeded
    with ``seed`` (or ``generator``), so the same prompts and seed give every model the same random stream: the
    differences between models are not luck of different streams. The model samples in eval mode and is put back
    in its mode afterwards."""
    if tokenizer.pad_token_id is None or tokenizer.pad_token_id == tokenizer.eos_token_id:
        raise UserError("the tokenizer needs a pad token distinct from EOS (load it with rlhf.models.load_tokenizer)")
    device = next(model.parameters()).device
    if generator is None:
        generator = torch.Generator(device=device).manual_seed(seed)
    was_training = model.training
    model.eval()
    out = Samples([], [], [], [], [])
    try:
        for start in range(0, len(prompts), batch_size):
            batch = list(prompts[start:start + batch_size])
            try:
                rollout = sample_batch(model, tokenizer, batch, max_new_tokens=max_new_tokens, temperature=temperature,
                                       top_k=top_k, top_p=top_p, generator=generator,
                                       max_prompt_length=max_prompt_length, device=device)
            except ValueError as e:  # a prompt that tokenises to nothing
                raise UserError(f"prompts {start + 1}-{start + len(batch)}: {e}") from None
            out.prompts += batch
            out.responses += decode_responses(tokenizer, rollout)
            out.lengths += [int(n) for n in rollout.lengths.tolist()]
            out.ended += [bool(e) for e in rollout.ended_with_eos(stop_token_ids(tokenizer)).tolist()]
            out.rollouts.append(rollout)
    finally:
        model.train(was_training)
    return out


def sequence_kl(policy: Any, reference: Any, rollout: Rollout, *, temperature: float = 1.0) -> torch.Tensor:
    """Per-response ``sum_t [log pi(y_t|.) - log ref(y_t|.)]`` over the response tokens: ``[B]``.

    For ``y ~ pi`` its mean estimates KL(pi || ref) of the response distributions (the k1 estimator; Schulman
    2020, "Approximating KL divergence"). Both log-probs come from a fresh forward on the rollout's ids and masks
    (the shift and mask of :func:`rlhf.sequence.sequence_logprobs`), of ``log_softmax(logits / temperature)``.
    ``policy=None`` takes pi's log-probs from the rollout itself (``rollout.logprobs``: the sampler's, at the
    temperature it sampled with, which ``temperature`` must then be), saving the policy forward.
    """

    def logprobs_of(model: Any) -> torch.Tensor:  # [B, T-1]
        logits = forward_logits(model, rollout.input_ids, rollout.attention_mask)
        return gather_token_logprobs(logits / temperature if temperature != 1.0 else logits, rollout.input_ids)

    with torch.no_grad():
        ref_logprobs = logprobs_of(reference)
        if policy is None:  # the response slice [:, P - 1:] lines up with rollout.logprobs and token_mask
            return ((rollout.logprobs - ref_logprobs[:, rollout.prompt_length - 1:]) * rollout.token_mask).sum(-1)
        logprobs = logprobs_of(policy)
    return ((logprobs - ref_logprobs) * shift_mask(rollout.response_mask * rollout.attention_mask)).sum(-1)
