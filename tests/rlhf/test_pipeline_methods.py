"""The pipeline's switches for the preference methods of issue 18 (run_kto, run_orpo, run_simpo,
run_online_dpo): each becomes a stage with derived paths, its models join the evaluation, and the report draws
them on the gold-vs-KL frontier."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from rl_core.infra.config import ConfigError
from rlhf.commands.dpo import DPOConfig
from rlhf.commands.kto import KTOConfig
from rlhf.commands.pipeline import PipelineConfig, run_pipeline, stage_config
from tests.rlhf.test_pipeline import tiny_config

NEW = ("kto", "orpo", "simpo", "online_dpo")
SMALL = {"max_steps": 2, "batch_size": 4, "save_every": 1, "log_every": 1, "tensorboard": False}


def _config(**switches) -> PipelineConfig:
    cfg = tiny_config(kto={**SMALL, "max_length": 48}, orpo={**SMALL, "max_length": 48},
                      simpo={**SMALL, "max_length": 48}, online_dpo={**SMALL, "max_new_tokens": 8})
    return dataclasses.replace(cfg, **switches)


def test_new_stages_are_off_by_default_and_derive_their_paths():
    cfg = PipelineConfig(output_dir="r")
    assert not any(cfg.enabled(s) for s in NEW)
    on = PipelineConfig(output_dir="r", run_kto=True, run_orpo=True, run_simpo=True, run_online_dpo=True)
    assert [s.name for s in on.stages][-5:] == [*NEW, "eval"]
    for s in ("kto", "orpo", "simpo"):
        c = stage_config(on, s)
        assert (c.output_dir, c.model, c.train_data) == (str(Path("r") / s), str(Path("r") / "sft"),
                                                         str(Path("r") / "prefs" / "train.jsonl"))
    assert stage_config(on, "orpo").loss_type == "orpo" and stage_config(on, "simpo").loss_type == "simpo"
    o = stage_config(on, "online_dpo")
    assert o.reward_model == str(Path("r") / "reward") and o.train_prompts.endswith("rl_prompts_train.jsonl")


def test_derived_fields_and_kinds_are_checked():
    with pytest.raises(ConfigError, match="kto.model is set by the pipeline"):
        PipelineConfig(output_dir="r", kto=dataclasses.replace(KTOConfig(), model="elsewhere"))
    with pytest.raises(ConfigError, match="orpo.loss_type must be orpo"):
        PipelineConfig(output_dir="r", orpo=DPOConfig(loss_type="sigmoid"))


def test_tiny_pipeline_with_every_new_method(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    state = run_pipeline(_config(run_ppo=False, run_dpo=False, run_kto=True, run_orpo=True, run_simpo=True,
                                 run_online_dpo=True), resume=True)
    assert {s["name"]: s["status"] for s in state["stages"]}["eval"] == "ran"
    names = [m["name"] for m in json.loads(Path("run/eval/eval.json").read_text())["models"]]
    for method in NEW:
        assert method in names and f"{method}@1" in names
    report = Path("run/report.md").read_text()
    for method in NEW:
        assert f"| {method} |" in report
