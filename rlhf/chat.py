"""Chat templates' stop tokens, and where a conversational example ends.

A chat template closes each assistant turn with its own end-of-turn token (ChatML's ``<|im_end|>``, Llama 3's
``<|eot_id|>``, Gemma's ``<end_of_turn>``), which need not be the tokenizer's EOS: a GPT-2 or Pythia tokenizer
given a ChatML template, or a Qwen2.5-base tokenizer, has EOS ``<|endoftext|>``. Two rules follow, one place each:

- **Stop tokens** (:func:`stop_token_ids`): a response ends at EOS or at the template's end of turn, in every
  sampler and in the saved ``generation_config.json`` (TRL likewise adds the end-of-turn id to the generation
  config's EOS ids), or a chat-tuned model never stops.
- **One end of turn per conversational example** (:func:`end_at_last_stop`): a rendered conversation ends at
  its final end-of-turn token -- no EOS appended after it (TRL appends EOS to non-conversational data only), and
  no text the template writes after it (ChatML's newline). The sampler stops exactly there, so SFT targets,
  preference pairs and the reward model's reading position (the last real token) all agree with what PPO
  generates and scores.

The end of turn is found from the template itself (:func:`end_of_turn_ids`): render a one-turn conversation,
take the token that follows the assistant's content when it is a special (added) token.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

_PROBE = "rlhfprobe"  # content of the probe turn: a word that no template writes itself


def special_ids(tokenizer: Any) -> set[int]:
    """Ids of the tokenizer's special and added special tokens (EOS, pad, ``<|im_end|>``, ...)."""
    ids = set(getattr(tokenizer, "all_special_ids", []) or [])
    for i, tok in (getattr(tokenizer, "added_tokens_decoder", None) or {}).items():
        if getattr(tok, "special", False):
            ids.add(int(i))
    return ids


def end_of_turn_ids(tokenizer: Any) -> list[int]:
    """The token the chat template closes an assistant turn with (``[]`` without a template or when the turn
    is closed by plain text)."""
    found: list[int] = []
    if getattr(tokenizer, "chat_template", None):
        try:
            text = tokenizer.apply_chat_template([{"role": "user", "content": "hi"},
                                                  {"role": "assistant", "content": _PROBE}], tokenize=False)
        except Exception:  # a template that refuses this probe (e.g. requires a system turn): no extra stop token
            text = ""
        at = text.rfind(_PROBE)
        if at >= 0:
            suffix = text[at + len(_PROBE):].lstrip(" ")
            ids = list(tokenizer(suffix, add_special_tokens=False)["input_ids"]) if suffix else []
            if ids and ids[0] in special_ids(tokenizer):
                found = [ids[0]]
    return found


def stop_token_ids(tokenizer: Any) -> list[int]:
    """EOS first, then the template's end of turn when it differs: every token a response stops on."""
    out = [tokenizer.eos_token_id] if tokenizer.eos_token_id is not None else []
    return out + [i for i in end_of_turn_ids(tokenizer) if i not in out]


def end_at_last_stop(ids: Sequence[int], tokenizer: Any) -> list[int]:
    """``ids`` of a rendered conversational completion cut right after its last stop token (EOS or end of
    turn); unchanged when it holds none (a template without an end-of-turn token: the caller appends EOS)."""
    ids, stops = list(ids), set(stop_token_ids(tokenizer))
    for j in range(len(ids) - 1, -1, -1):
        if ids[j] in stops:
            return ids[: j + 1]
    return ids
