"""Language-model stages (SFT, reward models, DPO, PPO) built on :mod:`rl_core`.

Import-light: this module only re-exports, lazily, so ``import rlhf`` loads no heavy library.
"""

from __future__ import annotations

import importlib
from typing import Any

_LAZY = {"RewardModel": "rlhf.reward_model"}

__all__ = list(_LAZY)


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'rlhf' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)
