"""Sequence scores for RL: a reward-model directory or a Python function, on decoded (prompt, response) pairs.

A *scorer* is ``scorer(prompts, responses) -> list[float]``, one score per pair. It is named in a config by one
string:

* a directory holding a reward model (``AutoModelForSequenceClassification`` with ``num_labels=1``, as
  ``rlhf reward`` saves it): loaded with :class:`rlhf.reward_model.RewardModel` and called through its
  ``score(prompts, responses, batch_size)`` (which owns the prompt/response formatting the model was
  trained on);
* ``"module:function"`` (e.g. ``"rlhf.tasks.sentiment:gold_judge"``): imported and called as
  ``function(prompts, responses)``.

Scores come back as python floats; a wrong count or a non-finite score is a :class:`UserError` naming the
scorer, because a NaN reward silently poisons every later update.
"""

from __future__ import annotations

import importlib
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from rl_core.infra.config import UserError
from rlhf.reward_model import RewardModel

__all__ = ["Scorer", "is_function_ref", "load_function", "load_scorer", "call_scorer", "scorer_name", "load_scorers",
           "score_each"]

Scorer = Callable[[Sequence[str], Sequence[str]], Sequence[float]]


def is_function_ref(spec: str) -> bool:
    """``"module:function"`` (a dotted module, one colon, an identifier) and not an existing path."""
    if ":" not in spec or Path(spec).exists():
        return False
    module, _, attr = spec.partition(":")
    return bool(module) and attr.isidentifier() and all(p.isidentifier() for p in module.split("."))


def load_function(ref: str, what: str = "function") -> Callable[..., Any]:
    """Import ``"module:function"``; a missing module or attribute is a one-line UserError."""
    module_name, _, attr = ref.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as e:
        raise UserError(f"{what} {ref!r}: cannot import module {module_name!r} ({e})") from None
    fn = getattr(module, attr, None)
    if not callable(fn):
        raise UserError(f"{what} {ref!r}: module {module_name!r} has no callable {attr!r}")
    return fn


def load_scorer(spec: str, *, device: Any = None, batch_size: int = 32, what: str = "scorer",
                dtype: str | None = None) -> Scorer:
    """A scorer from a reward-model directory or a ``"module:function"`` reference (see the module docstring);
    ``what`` names the config field in error messages; ``dtype`` is the reward model's (None: float32)."""
    if is_function_ref(spec):
        return load_function(spec, what)
    path = Path(spec).expanduser()
    if not path.is_dir():
        raise UserError(f"{what} {spec!r}: not a reward-model directory and not a 'module:function' reference")
    model = RewardModel.from_pretrained(str(path), device=device, dtype=dtype)

    def score(prompts: Sequence[str], responses: Sequence[str]) -> list[float]:
        return model.score(list(prompts), list(responses), batch_size=batch_size)

    score.reward_model = model  # type: ignore[attr-defined]  # for callers that want the underlying model
    return score


def call_scorer(scorer: Scorer, prompts: Sequence[str], responses: Sequence[str], name: str = "scorer") -> list[float]:
    """``scorer(prompts, responses)`` as floats, checked: one finite score per pair."""
    scores = scorer(list(prompts), list(responses))
    scores = [float(s) for s in scores]
    if len(scores) != len(prompts):
        raise UserError(f"{name} returned {len(scores)} scores for {len(prompts)} prompt/response pairs")
    bad = [i for i, s in enumerate(scores) if not math.isfinite(s)]
    if bad:
        i = bad[0]
        raise UserError(f"{name} returned a non-finite score ({scores[i]}) for pair {i}: "
                        f"prompt={prompts[i]!r} response={responses[i]!r}")
    return scores


# ----------------------------------------------------------------------------- several rewards
def scorer_name(spec: str) -> str:
    """The name a reward is logged under: a function's name, or a reward-model directory's last component."""
    return spec.partition(":")[2] if is_function_ref(spec) else Path(spec).expanduser().name


def load_scorers(specs: Sequence[str], *, device: Any = None, batch_size: int = 32,
                 what: Sequence[str] | None = None, dtype: str | None = None) -> list[tuple[str, Scorer]]:
    """``[(name, scorer)]`` of several reward specs (:func:`load_scorer` each); names are made unique by
    appending ``_<index>`` to a repeated one. ``what`` names each spec's config field in errors."""
    out: list[tuple[str, Scorer]] = []
    seen: set[str] = set()
    for i, spec in enumerate(specs):
        name = scorer_name(spec)
        name = f"{name}_{i}" if name in seen else name
        seen.add(name)
        out.append((name, load_scorer(spec, device=device, batch_size=batch_size,
                                      what=what[i] if what else f"reward {i}", dtype=dtype)))
    return out


def score_each(scorers: Sequence[tuple[str, Scorer]], prompts: Sequence[str], responses: Sequence[str]) -> Any:
    """``[N, K]`` float32 tensor: column k is scorer k's checked scores (:func:`call_scorer`) of the N pairs."""
    import torch  # heavy import: only where scores become tensors

    cols = [torch.tensor(call_scorer(s, prompts, responses, name), dtype=torch.float32) for name, s in scorers]
    return torch.stack(cols, dim=1)
