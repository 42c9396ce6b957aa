"""The one place where logits meet labels: the shift, prompt/response masks, log-probs.

Conventions (shapes):
- ``input_ids``, ``attention_mask``, ``response_mask``: ``[B, T]``; ``response_mask`` is 1 on
  the tokens whose log-prob is trained or scored (the completion / response / assistant
  turns), 0 on prompt and padding.
- Token log-probs are ``[B, T-1]``: entry ``t`` is log p(input_ids[t+1] | input_ids[:t+1]),
  so the mask that goes with them is ``response_mask[:, 1:]``.
- Position ids are always derived from the attention mask, so left and right padding give
  the same log-probs (a classic source of silent bugs in generation-time scoring).
"""

from __future__ import annotations

import torch

IGNORE_INDEX = -100


def position_ids_from_mask(attention_mask: torch.Tensor) -> torch.Tensor:
    """Positions counted over real tokens only: ``cumsum(mask) - 1``, 0 on left padding."""
    return (attention_mask.long().cumsum(-1) - 1).clamp(min=0)


def forward_logits(model: torch.nn.Module, input_ids: torch.Tensor, attention_mask: torch.Tensor) -> torch.Tensor:
    """Logits ``[B, T, V]`` with explicit position ids (padding-side independent)."""
    out = model(input_ids=input_ids, attention_mask=attention_mask,
                position_ids=position_ids_from_mask(attention_mask), use_cache=False)
    return out.logits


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


def sequence_logprobs(model: torch.nn.Module, input_ids: torch.Tensor, attention_mask: torch.Tensor,
                      response_mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-token log-probs ``[B, T-1]`` and their mask ``[B, T-1]`` (response tokens only)."""
    logits = forward_logits(model, input_ids, attention_mask)
    return gather_token_logprobs(logits, input_ids), shift_mask(response_mask * attention_mask)


def summed_logprobs(model: torch.nn.Module, input_ids: torch.Tensor, attention_mask: torch.Tensor,
                    response_mask: torch.Tensor) -> torch.Tensor:
    """Sum of response-token log-probs per sequence ``[B]`` (DPO's log pi(y|x))."""
    logprobs, mask = sequence_logprobs(model, input_ids, attention_mask, response_mask)
    return (logprobs * mask).sum(-1)


def completion_labels(input_ids: torch.Tensor, response_mask: torch.Tensor,
                      ignore_index: int = IGNORE_INDEX) -> torch.Tensor:
    """Labels for a Hugging Face LM loss: the input ids where ``response_mask`` is 1,
    ``ignore_index`` elsewhere (HF models shift internally)."""
    return torch.where(response_mask.bool(), input_ids, torch.full_like(input_ids, ignore_index))


def response_mask_after_eos(response_ids: torch.Tensor, eos_token_id: int, pad_token_id: int | None = None) -> torch.Tensor:
    """Mask ``[B, L]`` of generated tokens up to and including the first EOS.

    Everything after the first EOS (whatever the sampler wrote there, usually padding) is
    0, so no reward, KL or loss is ever placed beyond the end of a response. Rows with no
    EOS keep every token (up to padding, if ``pad_token_id`` is given and differs from EOS).

    Naive loop::

        for b in range(B):
            for t in range(L):
                mask[b, t] = 1
                if response_ids[b, t] == eos: break
    """
    is_eos = response_ids == eos_token_id
    # Number of EOS strictly before position t; a token is kept while that count is 0.
    eos_before = torch.cumsum(is_eos.long(), dim=-1) - is_eos.long()
    mask = (eos_before == 0).long()
    if pad_token_id is not None and pad_token_id != eos_token_id:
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
