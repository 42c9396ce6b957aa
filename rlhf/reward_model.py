"""The reward-model Python API: load a scalar reward model, score responses, compare two.

A reward model is a Hugging Face ``AutoModelForSequenceClassification`` with ``num_labels=1`` (what
``rlhf reward`` saves; TRL's reward models load too). Its score for a text is the linear head read at the
last real token, which for our inputs is the EOS appended to every response.

Example (after ``rlhf reward --config configs/sentiment/reward.yaml``)::

    from rlhf import RewardModel

    rm = RewardModel.from_pretrained("runs/sentiment/reward")      # a directory or a hub id; CPU or GPU (auto)
    rm.score(["i thought the acting", "the movie"],                # prompts
             ["was great .", "was boring and dull ."])             # responses -> [2.01, -1.6]
    rm.score_texts(["to be honest , the soundtrack was wonderful ."])  # whole texts -> [1.77]
    rm.prefer("the movie was", "great .", "awful .")               # P(first preferred) -> 0.944

Inputs are encoded exactly as in training (:func:`rlhf.pairs.encode_prompt_response`: prompt ids +
response ids + EOS, no other special tokens; message-list prompts go through the chat template), scored
in length-sorted batches under ``torch.inference_mode`` with explicit position ids, so the result does not
depend on the batch size, the padding side or the order of the inputs.

Checked behaviour of transformers 5 (``tests/rlhf/test_reward_model.py``): the sequence-classification
head pools at the rightmost token that is not ``pad_token_id``, which is the last real token for BOTH
padding sides (pad differs from EOS, :func:`rlhf.models.load_tokenizer` guarantees it); but GPT-2 does not
derive position ids from the attention mask, so left padding without explicit position ids gives wrong
scores. :func:`reward_scores` always passes them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch

from rl_core.infra.config import UserError
from rlhf.data import pad_sequences
from rlhf.fast_forward import classifier_scores
from rlhf.models import (adapter_task, fit_max_length, is_adapter_dir, load_reward_model, load_tokenizer,  # noqa: F401
                         model_max_length, resolve_model_source)
from rlhf.pairs import encode_prompt_response, fit_to_length
from rlhf.sequence import position_ids_from_mask

__all__ = ["RewardModel", "reward_scores", "score_sequences", "model_max_length", "fit_max_length"]


def reward_scores(model: torch.nn.Module, input_ids: torch.Tensor, attention_mask: torch.Tensor) -> torch.Tensor:
    """Scalar rewards ``[B]`` (float32) of a sequence-classification model (``num_labels=1``) on a padded
    batch ``[B, T]`` of either padding side: one forward pass, read at the last real token (the lean forward
    of :mod:`rlhf.fast_forward` for Llama-family models: the score head at that token only)."""
    position_ids = position_ids_from_mask(attention_mask)
    lean = classifier_scores(model, input_ids, attention_mask, position_ids)
    if lean is not None:
        return lean[:, 0].float()
    out = model(input_ids=input_ids, attention_mask=attention_mask, position_ids=position_ids, use_cache=False)
    return out.logits[:, 0].float()


@torch.inference_mode()
def score_sequences(model: torch.nn.Module, seqs: Sequence[Sequence[int]], *, pad_token_id: int,
                    batch_size: int = 32) -> list[float]:
    """Rewards of encoded sequences (each ending with EOS), in input order. Batches group similar lengths
    (sorted), right-padded, on the model's device; the caller puts the model in eval mode."""
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    device = next(model.parameters()).device
    order = sorted(range(len(seqs)), key=lambda i: -len(seqs[i]))
    scores = [0.0] * len(seqs)
    for start in range(0, len(order), batch_size):
        idx = order[start:start + batch_size]
        batch = [seqs[i] for i in idx]
        ids = pad_sequences(batch, pad_token_id, "right").to(device)
        mask = pad_sequences([[1] * len(s) for s in batch], 0, "right").to(device)
        for i, s in zip(idx, reward_scores(model, ids, mask).tolist()):
            scores[i] = float(s)
    return scores


def _resolve_device(device: str | torch.device | None) -> torch.device:
    if device is None or device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        return torch.device(device)
    except (RuntimeError, TypeError):
        raise UserError(f"device: expected cpu, cuda, cuda:N or auto, got {device!r}") from None


def _resolve_dtype(dtype: str | torch.dtype | None) -> torch.dtype:
    if dtype is None:
        return torch.float32
    if isinstance(dtype, torch.dtype):
        return dtype
    names = {"float32": torch.float32, "fp32": torch.float32, "bfloat16": torch.bfloat16, "bf16": torch.bfloat16,
             "float16": torch.float16, "fp16": torch.float16}
    if dtype not in names:
        raise UserError(f"dtype: expected one of {', '.join(names)}, got {dtype!r}")
    return names[dtype]


class RewardModel:
    """A scalar reward model with its tokenizer, ready to score (see the module docstring for an example).

    Build it with :meth:`from_pretrained`, or wrap an in-memory model and tokenizer directly. Calling the
    object, ``rm(prompts, responses)``, is :meth:`score` (the judge signature PPO and evaluation accept).
    """

    def __init__(self, model: torch.nn.Module, tokenizer: Any, *, device: str | torch.device | None = None,
                 max_length: int | None = None):
        self.device = _resolve_device(device)
        self.model = model.to(self.device).eval()
        self.tokenizer = tokenizer
        self.max_length = max_length or model_max_length(model, tokenizer)

    @classmethod
    def from_pretrained(cls, path_or_hub_id: str, device: str | torch.device | None = None,
                        dtype: str | torch.dtype | None = None) -> RewardModel:
        """Load a saved reward model (directory or hub id). ``device``: ``None``/``"auto"`` picks CUDA when
        available, else CPU; ``dtype``: ``None`` is float32 (``"bfloat16"`` halves memory on a GPU).

        A directory that holds a causal LM rather than a reward model is refused (its head would be random).
        """
        from transformers import AutoConfig

        if is_adapter_dir(path_or_hub_id):  # a LoRA reward model: the adapter's task type says what it is
            archs = [] if adapter_task(path_or_hub_id) == "SEQ_CLS" else ["a causal-LM adapter"]
        else:
            source, local_only = resolve_model_source(path_or_hub_id)
            config = AutoConfig.from_pretrained(source, local_files_only=local_only)
            archs = list(getattr(config, "architectures", None) or [])
        if archs and not any(a.endswith("ForSequenceClassification") for a in archs):
            raise UserError(f"{path_or_hub_id} is not a reward model (architectures: {', '.join(archs)}); "
                            "train one with `rlhf reward`, or pass a sequence-classification model")
        tokenizer = load_tokenizer(path_or_hub_id, padding_side="right")
        model = load_reward_model(path_or_hub_id, tokenizer, dtype=_resolve_dtype(dtype))
        return cls(model, tokenizer, device=device)

    # ------------------------------------------------------------------ scoring
    def score(self, prompts: Sequence[Any], responses: Sequence[Any], batch_size: int = 32) -> list[float]:
        """Reward of each ``(prompt, response)``: prompts are strings (or message lists), responses strings
        (or assistant message lists). Over-long inputs lose prompt tokens from the left first."""
        if isinstance(prompts, str) or isinstance(responses, str):
            raise TypeError("score() takes lists of prompts and responses; for one pair pass [prompt], [response]")
        if len(prompts) != len(responses):
            raise ValueError(f"{len(prompts)} prompts but {len(responses)} responses")
        seqs = []
        for prompt, response in zip(prompts, responses):
            p, r = encode_prompt_response(self.tokenizer, prompt, response)
            p, (r,) = fit_to_length(p, [r], self.max_length)
            seqs.append(p + r)
        return self.score_ids(seqs, batch_size=batch_size)

    def score_texts(self, texts: Sequence[str], batch_size: int = 32) -> list[float]:
        """Reward of each whole text (encoded as one response with no prompt, EOS appended)."""
        if isinstance(texts, str):
            raise TypeError("score_texts() takes a list of texts; for one text pass [text]")
        return self.score([""] * len(texts), list(texts), batch_size=batch_size)

    def prefer(self, prompt: Any, a: Any, b: Any) -> float:
        """Bradley-Terry probability that response ``a`` is preferred to ``b``: ``sigmoid(r(a) - r(b))``."""
        ra, rb = self.score([prompt, prompt], [a, b], batch_size=2)
        d = ra - rb
        return 1.0 / (1.0 + math.exp(-d)) if d >= 0 else math.exp(d) / (1.0 + math.exp(d))

    def __call__(self, prompts: Sequence[Any], responses: Sequence[Any]) -> list[float]:
        return self.score(prompts, responses)

    def score_ids(self, seqs: Sequence[Sequence[int]], batch_size: int = 32) -> list[float]:
        """Rewards of already encoded sequences (each ending with EOS), batched by length."""
        return score_sequences(self.model, seqs, pad_token_id=self.tokenizer.pad_token_id, batch_size=batch_size)

    def __repr__(self) -> str:
        name = getattr(self.model.config, "_name_or_path", "") or type(self.model).__name__
        return f"RewardModel({name!r}, device={str(self.device)!r})"
