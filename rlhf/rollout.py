"""Rollouts for RLHF: batched sampling from a causal LM with a KV cache, and the response masks.

A rollout of B prompts (P prompt columns, left-padded) and at most ``max_new_tokens`` sampled tokens is a
:class:`Rollout`; its tensors share one layout, the one :mod:`rlhf.sequence` expects::

    input_ids        [B, P + L]  left-padded prompt | response tokens; pad after a response's end
    attention_mask   [B, P + L]  1 on real prompt tokens and on response tokens up to and including
                                 the first EOS, 0 on padding (left of the prompt, right of the response)
    response_mask    [B, P + L]  1 on response tokens up to and including the first EOS, 0 elsewhere
    logprobs         [B, L]      log pi(token) of each sampled token under the temperature-scaled model
                                 distribution ``log_softmax(logits / temperature)``; 0 after the end

``L`` is the number of decoding steps actually taken (<= ``max_new_tokens``): the loop stops as soon as every
row has emitted EOS. Token log-probs of a fresh forward are ``[B, P + L - 1]`` (the shift of
:func:`rlhf.sequence.gather_token_logprobs`); the response part is ``[:, P - 1:]``, which is ``[B, L]`` and
lines up with ``logprobs`` and ``response_mask[:, P:]``.

Why our own sampler rather than ``model.generate``:

* it returns the sampling log-probs for free (PPO's ``old_logprobs``; no second forward pass);
* position ids are explicit (``cumsum(attention_mask) - 1``, as :func:`rlhf.sequence.position_ids_from_mask`),
  so a left-padded row generates exactly what it would alone;
* it is faster on the small batches RLHF uses: one forward per step with no logits-processor or
  stopping-criteria machinery, a prefill of the real prompt tokens only (not the left padding) that computes
  the last position's logits alone, and rows that have finished are
  dropped from the batch and from the KV cache (``Cache.batch_select_indices``), so the tail of the loop runs
  on the long responses only.

The token choice follows ``model.generate``'s sampling path (temperature, then top-k, then top-p, then a draw
from the softmax; ``argmax`` when greedy): greedy decoding gives generate's tokens exactly, and with
``draw="multinomial", compact=False`` so does sampling under the same seed (tests check both, and the log-probs
against a fresh forward). The default draw is inverse-CDF sampling (:func:`draw_tokens`), the same distribution
with one random number per row instead of ``torch.multinomial``'s per-entry cost.
Top-k/top-p truncation only shapes which token is drawn: the recorded log-prob is that of the untruncated
(temperature-scaled) distribution, the policy that PPO differentiates (TRL's convention too).
"""

from __future__ import annotations

import inspect
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import torch

from rlhf.data import encode_texts, pad_sequences
from rlhf.fast_forward import StaticCache, lean_hidden, lean_logits, lean_plan, lean_usable
from rlhf.sequence import is_stop_token, position_ids_from_mask, response_mask_after_eos

__all__ = ["Rollout", "encode_prompts", "filter_logits", "draw_tokens", "sample", "decode_responses"]


@dataclass
class Rollout:
    """One batch of sampled responses; see the module docstring for the layout and shapes."""

    input_ids: torch.Tensor  # [B, P + L]
    attention_mask: torch.Tensor  # [B, P + L]
    response_mask: torch.Tensor  # [B, P + L]
    logprobs: torch.Tensor  # [B, L]
    prompt_length: int  # P

    @property
    def response_ids(self) -> torch.Tensor:
        """``[B, L]`` the sampled tokens (pad after the first EOS)."""
        return self.input_ids[:, self.prompt_length:]

    @property
    def token_mask(self) -> torch.Tensor:
        """``[B, L]`` float mask of response tokens (up to and including the first EOS): aligned with
        ``logprobs`` and with the response slice ``[:, P - 1:]`` of shifted token log-probs."""
        return self.response_mask[:, self.prompt_length:].to(torch.float32)

    @property
    def lengths(self) -> torch.Tensor:
        """``[B]`` response lengths in tokens (the EOS included)."""
        return self.response_mask[:, self.prompt_length:].sum(-1)

    def ended_with_eos(self, eos_token_id: int | Sequence[int]) -> torch.Tensor:
        """``[B]`` bool: the response contains an EOS (or any stop token of a list): it finished rather than
        hitting ``max_new_tokens``."""
        return is_stop_token(self.response_ids, eos_token_id).any(-1)


def encode_prompts(tokenizer, prompts: Sequence[str], *, max_prompt_length: int | None = None,
                   device: torch.device | str | None = None) -> tuple[torch.Tensor, torch.Tensor, int]:
    """Tokenise prompts and left-pad them: ``(input_ids [B, P], attention_mask [B, P], n_truncated)``.

    Encoding is :func:`rlhf.data.encode_text` (no special tokens), the one SFT trains on, so a prompt's ids
    here are exactly the prompt ids the SFT model saw before its completions. Prompts longer than
    ``max_prompt_length`` tokens keep their LAST tokens (the part the response continues); ``n_truncated``
    counts them so the caller can report it. Padding is explicit (left), whatever the tokenizer's own
    ``padding_side`` says.
    """
    encoded = encode_texts(tokenizer, prompts)
    n_truncated = 0
    if max_prompt_length is not None:
        n_truncated = sum(len(ids) > max_prompt_length for ids in encoded)
        encoded = [ids[-max_prompt_length:] for ids in encoded]
    if any(len(ids) == 0 for ids in encoded):
        raise ValueError("a prompt tokenised to zero tokens; every prompt needs at least one token")
    input_ids = pad_sequences(encoded, tokenizer.pad_token_id, "left")
    attention_mask = pad_sequences([[1] * len(ids) for ids in encoded], 0, "left")
    return input_ids.to(device), attention_mask.to(device), n_truncated


def decode_responses(tokenizer, rollout: Rollout) -> list[str]:
    """Response texts: the tokens under the response mask, decoded without special tokens."""
    out = []
    for ids, mask in zip(rollout.response_ids.tolist(), rollout.token_mask.tolist()):
        out.append(tokenizer.decode([t for t, m in zip(ids, mask) if m], skip_special_tokens=True).strip())
    return out


def filter_logits(scores: torch.Tensor, top_k: int = 0, top_p: float = 1.0) -> torch.Tensor:
    """Top-k then top-p (nucleus) truncation of ``[B, V]`` scores, removed entries set to ``-inf``.

    The same rules as transformers' ``TopKLogitsWarper`` and ``TopPLogitsWarper`` (so sampling matches
    ``model.generate``): top-k keeps every score >= the k-th largest; top-p sorts ascending and removes the
    tokens whose cumulative probability is <= ``1 - top_p``, always keeping the most likely token.
    """
    if top_k and top_k > 0:
        k = min(top_k, scores.shape[-1])
        kth = torch.topk(scores, k, dim=-1).values[..., -1:]
        scores = scores.masked_fill(scores < kth, float("-inf"))
    if top_p < 1.0:
        sorted_scores, sorted_idx = torch.sort(scores, descending=False, dim=-1)
        cumulative = sorted_scores.softmax(dim=-1).cumsum(dim=-1)
        remove_sorted = cumulative <= (1.0 - top_p)
        remove_sorted[..., -1:] = False
        remove = remove_sorted.scatter(-1, sorted_idx, remove_sorted)
        scores = scores.masked_fill(remove, float("-inf"))
    return scores


def draw_tokens(probs: torch.Tensor, generator: torch.Generator | None = None,
                method: Literal["inverse_cdf", "multinomial"] = "inverse_cdf") -> torch.Tensor:
    """One token per row of ``probs`` ``[B, V]`` (rows sum to 1, zeros allowed): ``[B]`` long.

    ``inverse_cdf`` draws ``u ~ U[0, 1)`` per row and returns the first index whose cumulative probability
    exceeds ``u * total``: one random number per row instead of ``torch.multinomial``'s per-entry work, about
    15x faster on CPU for a vocabulary of a few hundred, and exactly the categorical distribution (a token of
    probability 0 has an empty interval and is never drawn). Naive form::

        u = random() * sum(p); c = 0
        for i, p_i in enumerate(p):
            c += p_i
            if c > u: return i
    """
    if method == "multinomial":
        return torch.multinomial(probs, num_samples=1, generator=generator).squeeze(1)
    if method != "inverse_cdf":
        raise ValueError(f"method must be 'inverse_cdf' or 'multinomial', got {method!r}")
    cdf = probs.cumsum(dim=-1)
    u = torch.rand((probs.shape[0], 1), generator=generator, device=probs.device, dtype=cdf.dtype) * cdf[:, -1:]
    return torch.searchsorted(cdf, u, right=True).squeeze(1).clamp(max=probs.shape[-1] - 1)


def _accepts_logits_to_keep(model: torch.nn.Module) -> bool:
    try:
        return "logits_to_keep" in inspect.signature(model.forward).parameters
    except (TypeError, ValueError):
        return False


@torch.no_grad()
def sample(
    model: torch.nn.Module,
    input_ids: torch.Tensor,
    attention_mask: torch.Tensor,
    *,
    max_new_tokens: int,
    eos_token_id: int | Sequence[int],
    pad_token_id: int,
    temperature: float = 1.0,
    top_k: int = 0,
    top_p: float = 1.0,
    do_sample: bool = True,
    generator: torch.Generator | None = None,
    compact: bool = True,
    draw: Literal["inverse_cdf", "multinomial"] = "inverse_cdf",
) -> Rollout:
    """Sample up to ``max_new_tokens`` tokens for each left-padded prompt row, with a KV cache.

    Args:
        model: a causal LM whose forward takes ``input_ids, attention_mask, position_ids, cache, use_cache``
            (transformers 5 names the KV cache argument ``cache``; it was ``past_key_values`` before).
        input_ids, attention_mask: ``[B, P]`` prompts, LEFT-padded (see :func:`encode_prompts`).
        max_new_tokens: the most tokens sampled per row.
        eos_token_id: a row that samples it (or any id of a list: EOS and the chat template's end of turn,
            :func:`rlhf.chat.stop_token_ids`) stops; the loop ends when every row has stopped.
        pad_token_id: written after a row's end (must differ from EOS for the masks to be unambiguous).
        temperature, top_k, top_p: as in ``model.generate`` (``top_k=0`` and ``top_p=1`` disable them).
        do_sample: ``False`` is greedy decoding (argmax of the logits).
        generator: RNG for the draws (``None`` = torch's global RNG, as ``model.generate``).
        compact: drop finished rows from the batch and the cache as they finish: faster, and the same
            distribution (greedy: the same tokens; sampled, a seed's draws fall to other rows once rows drop).
        draw: how a token is drawn from the (filtered) distribution, see :func:`draw_tokens`:
            ``"inverse_cdf"`` (one uniform per row: fast) or ``"multinomial"`` (``torch.multinomial``, what
            ``model.generate`` calls: with ``compact=False`` the same seed gives generate's exact tokens).

    Returns:
        A :class:`Rollout`. The model is run in whatever train/eval mode it is in (call ``model.eval()``
        first for dropout-free sampling).
    """
    if temperature <= 0:
        raise ValueError(f"temperature must be > 0, got {temperature}")
    if max_new_tokens < 1:
        raise ValueError(f"max_new_tokens must be >= 1, got {max_new_tokens}")
    if bool(is_stop_token(torch.tensor([pad_token_id]), eos_token_id)):
        raise ValueError("pad_token_id must differ from eos_token_id (else padding reads as end-of-response)")
    from transformers import DynamicCache

    device = input_ids.device
    B, P = input_ids.shape
    attention_mask = attention_mask.to(device=device, dtype=torch.long)
    tokens = torch.full((B, max_new_tokens), pad_token_id, dtype=torch.long, device=device)
    token_logprobs = torch.zeros((B, max_new_tokens), dtype=torch.float32, device=device)

    # Prefill: the whole prompt once, keeping only the last position's logits. Llama-family models run the lean
    # forward with a pre-allocated cache (rlhf.fast_forward: the same numbers without transformers' per-call
    # mask, cache and dispatch work); any other model its own forward with a DynamicCache.
    plan = lean_plan(model)
    if plan is not None and not lean_usable(plan, P + max_new_tokens):
        plan = None
    cache = StaticCache(plan, P + max_new_tokens) if plan is not None else DynamicCache(config=model.config)
    extra = {"logits_to_keep": 1} if plan is None and _accepts_logits_to_keep(model) else {}

    def last_logits(ids: torch.Tensor, positions: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """The float32 logits at the last position, the new keys/values appended to the cache."""
        if plan is not None:
            # a decode step through the cache's own path where it applies (the same numbers, less Python)
            hidden = cache.decode(ids, positions) if ids.shape[1] == 1 else None
            if hidden is None:
                hidden = lean_hidden(plan, ids, positions, mask, cache)[:, -1]
            return lean_logits(plan, hidden).float()
        return model(input_ids=ids, attention_mask=mask, position_ids=positions, cache=cache, use_cache=True,
                     **extra).logits[:, -1].float()

    position_ids = position_ids_from_mask(attention_mask)
    if plan is not None and not bool(attention_mask.all()):
        # the lean prefill on the real prompt tokens only (left padding was over half the rows in the demo); each
        # row's last token is its last real one, the last of its run in the packed order
        # (and the last layer past its keys and values at that token alone: lean_hidden's read)
        real = attention_mask.reshape(-1).nonzero().squeeze(-1)
        last = attention_mask.sum(-1).cumsum(0) - 1
        logits = lean_logits(plan, lean_hidden(plan, input_ids, position_ids, attention_mask, cache, packed=real,
                                               read=last)).float()
    else:
        logits = last_logits(input_ids, position_ids, attention_mask)

    rows = torch.arange(B, device=device)  # original row of each row of the (compacted) batch
    done = torch.zeros(B, dtype=torch.bool, device=device)  # finished rows still in the batch
    any_done = False  # whether done has a True, from the last step's sync (until then no row needs masking)
    if not isinstance(eos_token_id, int):
        stops = list(eos_token_id)
        eos_token_id = stops[0] if len(stops) == 1 else torch.as_tensor(stops, device=device)
    # The attention mask of the whole loop (prompt | max_new_tokens decoded slots), sliced per step rather
    # than grown; under SDPA each step's mask goes in 4-D, as given, so transformers builds none.
    attn = torch.cat([attention_mask, attention_mask.new_ones((B, max_new_tokens))], dim=1)
    if plan is not None:  # the decode steps' attention bias, made once (StaticCache.set_padding)
        cache.set_padding(attn, plan.base.embed_tokens.weight.dtype)
    mask_4d = getattr(model.config, "_attn_implementation", None) == "sdpa"
    unfiltered = not top_k and top_p >= 1.0
    next_position = position_ids[:, -1] + 1  # number of real tokens so far
    steps = 0
    for t in range(max_new_tokens):
        # Token choice, exactly as generate's sampling path: temperature -> top-k -> top-p -> multinomial.
        scores = logits / temperature if temperature != 1.0 else logits
        logp = torch.log_softmax(scores, dim=-1)
        if do_sample:
            probs = logp.exp() if unfiltered else torch.softmax(filter_logits(scores, top_k, top_p), dim=-1)
            next_tokens = draw_tokens(probs, generator, method=draw)
        else:
            next_tokens = torch.argmax(scores, dim=-1)
        # finished rows still in the batch write what their slots already hold: padding, log-prob 0
        if any_done:
            next_tokens = next_tokens.masked_fill(done, pad_token_id)
        chosen = logp.gather(-1, next_tokens.unsqueeze(-1)).squeeze(-1)
        if any_done:
            chosen = chosen.masked_fill(done, 0.0)
        if rows.shape[0] < B:  # compacted: the kept rows' slots
            tokens[rows, t], token_logprobs[rows, t] = next_tokens, chosen
        else:  # every row still in the batch: whole columns
            tokens[:, t], token_logprobs[:, t] = next_tokens, chosen
        steps = t + 1
        done = done | is_stop_token(next_tokens, eos_token_id)
        n_done = int(done.sum())  # the step's one host sync (on an accelerator it waits for the step's kernels)
        if n_done == done.shape[0] or t == max_new_tokens - 1:
            break
        any_done = n_done > 0
        # Dropping rows copies the KV cache once (about what one decode step's cache append costs), so wait
        # until an eighth of the batch has finished; finished rows kept meanwhile just decode padding. (A
        # sixteenth before 2026-12-25: an eighth was 3% faster at batch 64 and 6% at 16 on the demo's model.)
        if compact and n_done >= max(1, done.shape[0] // 8):
            keep = (~done).nonzero().squeeze(-1)
            cache.select_rows(keep) if plan is not None else cache.batch_select_indices(keep)
            rows, attn, next_position, next_tokens = rows[keep], attn[keep], next_position[keep], next_tokens[keep]
            done, any_done = done[keep], False
        # Decode step: one new token per row; the cache holds every earlier key/value.
        step_mask = attn[:, : P + t + 1]
        if plan is None and mask_4d:
            step_mask = step_mask.bool()[:, None, None]
        logits = last_logits(next_tokens.unsqueeze(-1), next_position.unsqueeze(-1), step_mask)
        next_position = next_position + 1
    if plan is not None:
        # the kept KV store is free for the next rollout (after an exception the cache's collection frees it)
        cache.release()

    response_ids = tokens[:, :steps]
    response_mask = response_mask_after_eos(response_ids, eos_token_id)  # ends at the first EOS
    return Rollout(
        input_ids=torch.cat([input_ids, response_ids], dim=1),
        attention_mask=torch.cat([attention_mask, response_mask], dim=1),
        response_mask=torch.cat([torch.zeros_like(attention_mask), response_mask], dim=1),
        logprobs=token_logprobs[:, :steps] * response_mask,
        prompt_length=P,
    )
