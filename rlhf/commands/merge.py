"""``rlhf merge ADAPTER_DIR --output_dir DIR``: fold a LoRA adapter into its base and save a plain HF directory.

The result loads with ``AutoModelForCausalLM.from_pretrained(DIR)`` (or, for a reward-model adapter,
``AutoModelForSequenceClassification``) with no ``peft`` installed, and its logits equal the adapter model's
up to float rounding (``W + (alpha / r) * B A`` computed once instead of per forward; Hu et al. 2022, sec. 4.1).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from rl_core.infra.config import UserError, option
from rlhf.adapters import merge_to_dir


@dataclass
class MergeConfig:
    """``rlhf merge``: a LoRA adapter directory -> a plain merged model directory."""

    adapter_dir: str = option("", "the adapter directory (adapter_config.json, adapter weights, tokenizer)")
    output_dir: str = option("", "where to write the merged model")
    kind: Literal["auto", "causal_lm", "reward"] = option("auto", "what the adapter adapts: auto (from its "
                                                          "task_type), causal_lm or reward")
    overwrite: bool = option(False, "replace an output_dir that already holds files")


def run_merge(cfg: MergeConfig) -> Path:
    import shutil

    # (checked here, not in __post_init__: the config is also built from a YAML file alone, before the flags)
    if not cfg.adapter_dir.strip() or not cfg.output_dir.strip():
        raise UserError("usage: rlhf merge ADAPTER_DIR --output_dir DIR")
    out = Path(cfg.output_dir)
    if out.exists() and any(out.iterdir()):
        if not cfg.overwrite:
            raise UserError(f"{out} already holds files (pass --overwrite true to replace them)")
        shutil.rmtree(out)
    if out.resolve() == Path(cfg.adapter_dir).resolve():
        raise UserError("output_dir must differ from adapter_dir")
    merge_to_dir(cfg.adapter_dir, out, kind=cfg.kind)
    print(f"merged {cfg.adapter_dir} into a plain model directory: {out}", file=sys.stderr)
    return out
