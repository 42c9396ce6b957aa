"""rl_core.control: the shared core applied to Gymnasium control tasks.

``ControlConfig`` (config.py, stdlib only), ``ActorCritic`` (agents.py), ``RolloutCollector`` and
the evaluator (rollout.py), ``train_control`` (train.py). Re-exports only, and lazily: importing
this package loads neither torch nor gymnasium.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "ControlConfig": "rl_core.control.config",
    "ActorCritic": "rl_core.control.agents",
    "RolloutCollector": "rl_core.control.rollout",
    "Normalizer": "rl_core.control.rollout",
    "make_vec_env": "rl_core.control.rollout",
    "evaluate_episodes": "rl_core.control.rollout",
    "train_control": "rl_core.control.train",
    "evaluate_checkpoint": "rl_core.control.train",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'rl_core.control' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
