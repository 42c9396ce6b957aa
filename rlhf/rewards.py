"""Simple reward functions for ``module:function`` scorers: shaping terms to add to a reward model's score.

Each takes ``(prompts, responses)`` and returns one float per response, the scorer signature of
:mod:`rlhf.scorers`, so it can stand beside a reward model in ``rlhf ppo --extra_rewards`` (with a weight in
``reward_weights``) or be a reward on its own::

    extra_rewards: [rlhf.rewards:response_words]
    reward_weights: [1.0, -0.1]        # reward model, then 0.1 per word as a length penalty
"""

from __future__ import annotations

from collections.abc import Sequence

__all__ = ["response_words", "response_chars"]


def response_words(prompts: Sequence[str], responses: Sequence[str]) -> list[float]:
    """Words per response (whitespace-separated); with a negative weight, a length penalty."""
    return [float(len(r.split())) for r in responses]


def response_chars(prompts: Sequence[str], responses: Sequence[str]) -> list[float]:
    """Characters per response (surrounding whitespace stripped)."""
    return [float(len(r.strip())) for r in responses]
