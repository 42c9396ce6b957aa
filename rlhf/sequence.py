"""The one place where logits meet labels: the shift, prompt/response masks, log-probs.

Conventions (shapes):
- ``input_ids``, ``attention_mask``, ``response_mask``: ``[B, T]``; ``response_mask`` is 1 on
  the tokens whose log-prob is trained or scored (the completion / response / assistant
  turns), 0 on prompt and padding.
- Token log-probs are ``[B, T-1]``: entry ``t`` is log p(input_ids[t+1] | input_ids[:t+1]),
  so the mask that goes with them is ``response_mask[:, 1:]``.
- Position ids are always derived from the attention mask, so left and right padding give
  the same log-probs (a classic source of silent bugs in generation-time scoring).

Two ways of doing less work, each with the same numbers as the plain computation (to float tolerance;
``tests/rlhf/test_speed_equivalence.py``):

- :func:`sequence_logprobs` runs the LM head only at the positions whose log-probs are used (the masked
  targets), through transformers' ``logits_to_keep`` boolean mask, instead of over every position;
- :func:`shared_prompt_layout` / :func:`shared_prompt_logprobs` put a preference pair in ONE row, ``prompt |
  chosen | rejected``, with position ids that restart after the prompt for the rejected response and a 4-D
  attention mask under which neither response sees the other: the prompt is computed once per pair instead of
  twice, and the row is ``P + C + R`` wide instead of two rows of ``P + max(C, R)`` (prefix sharing: Wang and
  Hegde 2024, "Accelerating Direct Preference Optimization with Prefix Sharing").

Every forward here goes through :func:`rlhf.fast_forward.causal_lm_logits`: Llama-family models run a lean
functional forward of their own weights (same numbers, less per-call overhead), any other model its HF forward.
"""

from __future__ import annotations

import inspect
from collections.abc import Sequence

import torch
import torch.nn.functional as F

from rlhf.fast_forward import causal_lm_logits

IGNORE_INDEX = -100


def position_ids_from_mask(attention_mask: torch.Tensor) -> torch.Tensor:
    """Positions counted over real tokens only: ``cumsum(mask) - 1``, 0 on left padding."""
    return (attention_mask.long().cumsum(-1) - 1).clamp(min=0)


def forward_logits(model: torch.nn.Module, input_ids: torch.Tensor, attention_mask: torch.Tensor) -> torch.Tensor:
    """Logits ``[B, T, V]`` with explicit position ids (padding-side independent)."""
    return causal_lm_logits(model, input_ids, attention_mask, position_ids_from_mask(attention_mask))


def response_logits(model: torch.nn.Module, input_ids: torch.Tensor, attention_mask: torch.Tensor,
                    prompt_length: int) -> torch.Tensor:
    """Logits ``[B, T - P + 1, V]`` at the positions that predict a rollout's response tokens (``P - 1 .. T - 1``
    of left-padded prompts of length ``P``), computed there only: the LM head and the last layer's row-wise work
    (``logits_to_keep`` as an int; a model without it runs in full and is sliced). Then
    ``gather_token_logprobs(logits, input_ids[:, P - 1:])`` is the response tokens' log-probs ``[B, T - P]``, the
    full forward's ``[:, P - 1:]``."""
    n = input_ids.shape[1] - prompt_length + 1
    position_ids = position_ids_from_mask(attention_mask)
    if accepts_logits_to_keep(model):
        return causal_lm_logits(model, input_ids, attention_mask, position_ids, n)
    return causal_lm_logits(model, input_ids, attention_mask, position_ids)[:, -n:]


def gather_token_logprobs(logits: torch.Tensor, input_ids: torch.Tensor) -> torch.Tensor:
    """log p(x_{t+1} | x_{<=t}) for every position: ``[B, T-1]`` (the shift happens here).

    Naive form: ``log_softmax(logits[:, :-1], -1).gather(-1, input_ids[:, 1:, None])``.
    Computed as ``logit[label] - logsumexp(logits)`` to avoid materialising a second
    ``[B, T, V]`` tensor of log-probs.
    """
    logits = logits[:, :-1].float()
    labels = input_ids[:, 1:]
    picked = logits.gather(-1, labels.unsqueeze(-1)).squeeze(-1)
    return picked - torch.logsumexp(logits, dim=-1)


def token_entropy(logits: torch.Tensor) -> torch.Tensor:
    """Entropy of the next-token distribution at each shifted position: ``[B, T-1]``."""
    logp = torch.log_softmax(logits[:, :-1].float(), dim=-1)
    return -(logp.exp() * logp).sum(-1)


def shift_mask(response_mask: torch.Tensor) -> torch.Tensor:
    """The mask aligned with shifted token log-probs: ``response_mask[:, 1:]`` as float."""
    return response_mask[:, 1:].to(torch.float32)


def label_logprobs(logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """``log_softmax(logits)[label]`` for logits ``[..., V]`` and labels ``[...]``, already aligned (no shift),
    as one fused log-softmax + NLL (``cross_entropy``) in float32."""
    nll = F.cross_entropy(logits.reshape(-1, logits.shape[-1]).float(), labels.reshape(-1), reduction="none")
    return -nll.view(labels.shape)


def core_model(model: torch.nn.Module) -> torch.nn.Module:
    """The Hugging Face model inside a training loop's wrappers (DDP's ``.module``, a peft model's base model,
    the LoRA reference :class:`rlhf.adapters.AdapterDisabled`): the object whose ``forward`` signature and
    ``config`` say what the model supports."""
    from rlhf.adapters import AdapterDisabled  # here: rlhf.adapters imports the model stack

    model = model.model if isinstance(model, AdapterDisabled) else getattr(model, "module", model)
    return model.get_base_model() if hasattr(model, "get_base_model") else model


def accepts_logits_to_keep(model: torch.nn.Module) -> bool:
    """True when the model's forward takes ``logits_to_keep`` (transformers' causal LMs: an int, or a ``[B, T]``
    bool mask of the positions whose logits are computed, returned flattened ``[N, V]``)."""
    try:
        return "logits_to_keep" in inspect.signature(core_model(model).forward).parameters
    except (TypeError, ValueError):
        return False


def sequence_logprobs(model: torch.nn.Module, input_ids: torch.Tensor, attention_mask: torch.Tensor,
                      response_mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-token log-probs ``[B, T-1]`` and their mask ``[B, T-1]`` (response tokens only).

    Only the masked entries are computed: the LM head runs at the target positions alone (``logits_to_keep``;
    a model without it gets the full logits), and entries where the mask is 0 are 0. Naive form::

        logp = log_softmax(model(input_ids).logits[:, :-1], -1).gather(-1, input_ids[:, 1:, None])[..., 0]
        return logp * mask, mask
    """
    mask = shift_mask(response_mask * attention_mask)
    if not accepts_logits_to_keep(model):
        return gather_token_logprobs(forward_logits(model, input_ids, attention_mask), input_ids), mask
    target = mask.bool()
    keep = torch.zeros_like(input_ids, dtype=torch.bool)
    keep[:, :-1] = target  # the logits at t score token t + 1
    logits = causal_lm_logits(model, input_ids, attention_mask, position_ids_from_mask(attention_mask), keep)
    picked = label_logprobs(logits, input_ids[:, 1:][target])  # [N], row-major like the kept positions
    return torch.zeros(target.shape, dtype=picked.dtype, device=picked.device).masked_scatter(target, picked), mask


def summed_logprobs(model: torch.nn.Module, input_ids: torch.Tensor, attention_mask: torch.Tensor,
                    response_mask: torch.Tensor) -> torch.Tensor:
    """Sum of response-token log-probs per sequence ``[B]`` (DPO's log pi(y|x))."""
    logprobs, mask = sequence_logprobs(model, input_ids, attention_mask, response_mask)
    return (logprobs * mask).sum(-1)


def shared_prompt_layout(batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor] | None:
    """One row per preference pair, ``prompt | chosen | rejected``, from a padded pair batch (either padding
    side; :class:`rlhf.pairs.PreferenceCollator`'s ``chosen_*`` / ``rejected_*`` tensors). None when a pair's two
    sequences do not share their prompt tokens, or a prompt is empty (then use the plain ``[2B, T]`` batch).

    Returns ``[B, W]`` tensors, ``W = max(P + C + R)``: ``input_ids``; ``position_ids`` (``0..P+C-1`` on prompt
    and chosen, ``P..P+R-1`` on rejected: each response sits where it sits after the prompt alone);
    ``segment_ids`` (0 prompt, 1 chosen, 2 rejected, -1 padding); ``source_index`` (on each response token, the
    position whose logits predict it: the previous position, except that the first rejected token is predicted
    from the last prompt token); the 4-D bool ``attention_mask`` ``[B, 1, W, W]`` (query q sees key k when
    ``k <= q`` and k is in the prompt or in q's own segment; padding sees itself only); and the ``[B]`` indices
    ``chosen_last`` / ``rejected_last`` of each response's last token (where a reward model reads its score).
    Naive form of the mask::

        allowed[q, k] = k <= q and seg[k] >= 0 and (seg[k] == 0 or seg[k] == seg[q])  (or q == k)
    """
    c_ids, r_ids = batch["chosen_input_ids"], batch["rejected_input_ids"]
    c_real, r_real = batch["chosen_attention_mask"].bool(), batch["rejected_attention_mask"].bool()
    c_resp = batch["chosen_response_mask"].bool() & c_real
    r_resp = batch["rejected_response_mask"].bool() & r_real
    P, C, R = (c_real & ~c_resp).sum(-1), c_resp.sum(-1), r_resp.sum(-1)
    if not torch.equal(P, (r_real & ~r_resp).sum(-1)) or bool((P == 0).any()):
        return None
    B, T = c_ids.shape
    device = c_ids.device
    j = torch.arange(int((P + C + R).max()), device=device).expand(B, -1)
    P_, C_, R_ = P[:, None], C[:, None], R[:, None]
    seg = torch.where(j < P_, 0, torch.where(j < P_ + C_, 1, torch.where(j < P_ + C_ + R_, 2, -1)))
    # the column of layout position j in each side's padded row (real tokens start at the first 1 of the mask)
    c_start, r_start = c_real.int().argmax(-1)[:, None], r_real.int().argmax(-1)[:, None]
    c_tok = c_ids.gather(1, (c_start + j).clamp(max=T - 1))
    r_tok = r_ids.gather(1, (r_start + j - torch.where(seg == 2, C_, 0)).clamp(0, T - 1))
    prompt = seg == 0
    if not torch.equal(c_tok[prompt], r_tok[prompt]):
        return None
    W = j.shape[1]
    k, q = seg[:, None, :], seg[:, :, None]
    causal = torch.ones(W, W, dtype=torch.bool, device=device).tril()
    allowed = (causal & (k >= 0) & ((k == 0) | (k == q))) | torch.eye(W, dtype=torch.bool, device=device)
    return {"input_ids": torch.where(seg == 2, r_tok, c_tok),
            "position_ids": torch.where(seg == 2, j - C_, torch.where(seg >= 0, j, 0)),
            "segment_ids": seg, "attention_mask": allowed[:, None],
            "source_index": torch.where((seg == 2) & (j == P_ + C_), P_ - 1, j - 1).clamp(min=0),
            "chosen_last": P + C - 1, "rejected_last": P + C + R - 1}


def supports_shared_prompt(model: torch.nn.Module, width: int) -> bool:
    """Whether ``model`` can run a :func:`shared_prompt_layout` row of ``width`` tokens: SDPA attention (which
    takes a 4-D bool mask as given; flash-attention kernels take no mask, eager ones an additive one) and no
    sliding window narrower than the row (a custom mask replaces the window)."""
    cfg = core_model(model).config
    window = getattr(cfg, "sliding_window", None)
    return getattr(cfg, "_attn_implementation", None) == "sdpa" and (not window or width <= window)


def shared_prompt_logprobs(model: torch.nn.Module, layout: dict[str, torch.Tensor]
                           ) -> tuple[torch.Tensor, torch.Tensor]:
    """Summed response log-probs ``(chosen [B], rejected [B])`` of a :func:`shared_prompt_layout` batch: one
    forward, the LM head only at the positions that predict a response token (``logits_to_keep``). Equal to
    :func:`summed_logprobs` of each side on its own (to float tolerance)."""
    ids, seg, src = layout["input_ids"], layout["segment_ids"], layout["source_index"]
    B, W = ids.shape
    target = seg > 0
    # position P-1 predicts both first response tokens: kept once, read twice
    keep = torch.zeros((B, W), dtype=torch.int32, device=ids.device).scatter_add_(1, src, target.int()) > 0
    logits = causal_lm_logits(model, ids, layout["attention_mask"], layout["position_ids"], keep)  # [N, V], row-major
    row = (keep.flatten().cumsum(0) - 1).view(B, W).gather(1, src)[target]
    per_token = torch.zeros((B, W), dtype=torch.float32, device=ids.device).masked_scatter(
        target, label_logprobs(logits[row], ids[target]))
    return (per_token * (seg == 1)).sum(-1), (per_token * (seg == 2)).sum(-1)


def completion_labels(input_ids: torch.Tensor, response_mask: torch.Tensor,
                      ignore_index: int = IGNORE_INDEX) -> torch.Tensor:
    """Labels for a Hugging Face LM loss: the input ids where ``response_mask`` is 1,
    ``ignore_index`` elsewhere (HF models shift internally)."""
    return torch.where(response_mask.bool(), input_ids, torch.full_like(input_ids, ignore_index))


def is_stop_token(ids: torch.Tensor, stop_ids: int | Sequence[int] | torch.Tensor) -> torch.Tensor:
    """Bool mask of ``ids`` that are a stop token: EOS, or any of several (EOS and a chat template's end of
    turn, :func:`rlhf.chat.stop_token_ids`), given as a list or as a 1-D tensor on ``ids``' device (what a
    sampler that tests every step passes, made once)."""
    if isinstance(stop_ids, int):
        return ids == stop_ids
    if isinstance(stop_ids, torch.Tensor):
        return torch.isin(ids, stop_ids.to(device=ids.device, dtype=ids.dtype))
    return torch.isin(ids, torch.as_tensor(list(stop_ids), dtype=ids.dtype, device=ids.device))


def response_mask_after_eos(response_ids: torch.Tensor, eos_token_id: int | Sequence[int],
                            pad_token_id: int | None = None) -> torch.Tensor:
    """Mask ``[B, L]`` of generated tokens up to and including the first EOS (or any stop token of a list).

    Everything after the first EOS (whatever the sampler wrote there, usually padding) is
    0, so no reward, KL or loss is ever placed beyond the end of a response. Rows with no
    EOS keep every token (up to padding, if ``pad_token_id`` is given and differs from EOS).

    Naive loop::

        for b in range(B):
            for t in range(L):
                mask[b, t] = 1
                if response_ids[b, t] == eos: break
    """
    is_eos = is_stop_token(response_ids, eos_token_id)
    # Number of EOS strictly before position t; a token is kept while that count is 0.
    eos_before = torch.cumsum(is_eos.long(), dim=-1) - is_eos.long()
    mask = (eos_before == 0).long()
    if pad_token_id is not None and not bool(is_stop_token(torch.tensor([pad_token_id]), eos_token_id)):
        mask = mask * (response_ids != pad_token_id).long()
    return mask


def last_token_index(mask: torch.Tensor) -> torch.Tensor:
    """Index of the last position where ``mask`` is 1, per row ``[B]`` (-1 when none).

    Used to read a reward model at the last real token and to place the score on the
    last response token; works for either padding side.
    """
    T = mask.shape[-1]
    idx = torch.arange(T, device=mask.device).expand_as(mask)
    return torch.where(mask.bool(), idx, torch.full_like(idx, -1)).max(dim=-1).values
