"""Every YAML experiment under configs/sentiment and configs/control resolves against its command's typed config.

A shipped config with a misspelt key or a wrong type would otherwise only fail when a user runs it. The command
is the file name's first word (``sft_long.yaml`` -> ``rlhf sft``); ppo-family configs (rloo, grpo) are ``rlhf ppo``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
PPO_FAMILY = {"rloo", "grpo", "reinforce"}
SENTIMENT = sorted((REPO / "configs" / "sentiment").glob("*.yaml"))
CONTROL = sorted((REPO / "configs" / "control").glob("*.yaml"))


def _command(path: Path) -> str:
    if path.parent.name == "control":
        return "control"
    stem = path.stem.split("_")[0]
    return "ppo" if stem in PPO_FAMILY else stem


@pytest.mark.parametrize("path", SENTIMENT + CONTROL, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_shipped_config_resolves(path):
    from cli.config import resolve_config
    from cli.main import COMMANDS, _import

    cls = _import(COMMANDS[_command(path)].config)
    cfg = resolve_config(cls, str(path), argparse.Namespace())
    assert cfg.output_dir  # every shipped experiment says where it writes


def test_sentiment_configs_found():
    names = {p.stem for p in SENTIMENT}
    assert {"task", "pretrain", "sft", "sft_long", "preferences", "preferences_long", "reward", "dpo", "dpo_long",
            "ppo", "rloo", "grpo", "pipeline"} <= names
