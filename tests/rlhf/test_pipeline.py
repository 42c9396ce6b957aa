"""rlhf.commands.pipeline on the tiny config: the whole chain end to end, skipping, re-running downstream, resuming.

One tiny run is built once per module; each test copies it and works on the copy. Paths are relative
(``run``) and each test runs in its own working directory, so a copy's saved stage configs equal the original's.
"""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
import time
from pathlib import Path

import pytest

from cli.config import build_config, load_yaml
from rl_core.infra.config import ConfigError
from rlhf.commands.pipeline import STAGES, PipelineConfig, run_pipeline, stage_config

TINY = Path(__file__).resolve().parents[1] / "configs" / "pipeline_tiny.yaml"
RUN = "run"


def tiny_config(**sections) -> PipelineConfig:
    """The tiny pipeline config, with ``section={"field": value}`` overrides."""
    data = load_yaml(TINY)
    for name, values in sections.items():
        data[name] = {**data.get(name, {}), **values}
    return build_config(PipelineConfig, {**data, "output_dir": RUN})


def statuses(state) -> dict[str, str]:
    return {s["name"]: s["status"] for s in state["stages"]}


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """A finished tiny pipeline run: (the directory holding ``run/``, the state, CPU seconds it took)."""
    import os

    root = tmp_path_factory.mktemp("pipeline")
    cwd = os.getcwd()
    os.chdir(root)
    try:
        t0 = time.process_time()
        state = run_pipeline(tiny_config(), resume=True)  # --resume on a fresh directory runs everything
        cpu_seconds = time.process_time() - t0
    finally:
        os.chdir(cwd)
    return root, state, cpu_seconds


@pytest.fixture
def run_copy(built, tmp_path, monkeypatch):
    root, _, _ = built
    shutil.copytree(root / RUN, tmp_path / RUN)
    monkeypatch.chdir(tmp_path)
    return tmp_path / RUN


def test_tiny_pipeline_end_to_end(built):
    root, state, cpu_seconds = built
    run = root / RUN
    # CPU time, not wall time: CI machines are shared (about 15 s on an idle core; 2 minutes is the budget)
    assert cpu_seconds < 120, f"the tiny pipeline took {cpu_seconds:.0f} CPU seconds"
    assert statuses(state) == {s.name: "ran" for s in STAGES if PipelineConfig().enabled(s.name)} | {"report": "ran"}
    for stage in ("task", "base", "sft", "prefs", "reward", "ppo", "dpo", "eval"):
        assert (run / stage / "config.yaml").is_file() and (run / stage / "pipeline_stage.json").is_file(), stage
    for stage in ("base", "sft", "reward", "ppo", "dpo"):
        assert (run / stage / "config.json").is_file(), f"{stage} holds a plain HF model"
    # eval: SFT, each policy's intermediate models (save_every 1 of 2 steps) and its final model
    names = [m["name"] for m in json.loads((run / "eval" / "eval.json").read_text())["models"]]
    assert names == ["sft", "ppo@1", "ppo", "dpo@1", "dpo"]
    # the report and every figure it references
    report = (run / "report.md").read_text()
    figures = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", report)
    assert "figures/frontier.png" in figures and "figures/reward_accuracy.png" in figures
    assert any(f.startswith("figures/curves_") for f in figures)
    for f in figures:
        assert (run / f).is_file() and (run / f).stat().st_size > 1000, f
    for heading in ("## Evaluation", "## Gold score against KL", "## Sample completions", "## Reward model",
                    "## Training curves"):
        assert heading in report
    state_file = json.loads((run / "pipeline.json").read_text())
    assert [s["name"] for s in state_file["stages"]][-1] == "report"


def test_second_run_skips_every_stage(run_copy):
    stamps = {p: p.stat().st_mtime_ns for p in run_copy.glob("*/summary.json")}
    state = run_pipeline(tiny_config(), resume=True)
    assert {k: v for k, v in statuses(state).items() if k != "report"} == \
        {s.name: "skipped" for s in STAGES if PipelineConfig().enabled(s.name)}
    assert {p: p.stat().st_mtime_ns for p in run_copy.glob("*/summary.json")} == stamps


def test_changed_stage_config_reruns_it_and_downstream(run_copy):
    # reward feeds ppo and the evaluation; dpo reads the preference pairs, not the reward model
    state = run_pipeline(tiny_config(reward={"lr": 3e-4}), resume=True)
    s = statuses(state)
    assert [s[k] for k in ("task", "base", "sft", "prefs", "dpo")] == ["skipped"] * 5
    assert [s[k] for k in ("reward", "ppo", "eval")] == ["ran"] * 3
    # and the next run with the same change skips everything again
    again = statuses(run_pipeline(tiny_config(reward={"lr": 3e-4}), resume=True))
    assert {k for k, v in again.items() if v != "skipped"} == {"report"}


def test_interrupted_stage_resumes(run_copy, monkeypatch):
    from rlhf import engine

    finish = engine.Run.finish

    def killed(self, *args, **kwargs):
        if self.stage == "dpo":
            raise RuntimeError("killed")
        return finish(self, *args, **kwargs)

    # dpo for 3 steps now (save_every 1: a checkpoint per step), killed just before it would finish
    monkeypatch.setattr(engine.Run, "finish", killed)
    with pytest.raises(RuntimeError, match="killed"):
        run_pipeline(tiny_config(dpo={"max_steps": 3}), resume=True)
    marker = json.loads((run_copy / "dpo" / "pipeline_stage.json").read_text())
    assert marker["status"] == "running" and (run_copy / "dpo" / "checkpoints").is_dir()
    monkeypatch.setattr(engine.Run, "finish", finish)
    state = run_pipeline(tiny_config(dpo={"max_steps": 3}), resume=True)
    s = statuses(state)
    assert s["dpo"] == "resumed" and s["ppo"] == "skipped" and s["eval"] == "ran"
    summary = json.loads((run_copy / "dpo" / "summary.json").read_text())
    assert summary["steps"] == 3 and summary["resumed_from"].endswith("step-0000003")


def test_fresh_run_without_resume_reruns_everything(run_copy):
    state = run_pipeline(dataclasses.replace(tiny_config(), run_ppo=False, run_dpo=False), resume=False)
    assert set(statuses(state).values()) == {"ran"}
    assert "ppo" not in statuses(state)


def test_stage_configs_are_derived_from_the_run_dir():
    cfg = build_config(PipelineConfig, {"output_dir": "r", "sft": {"lr": 1e-3}})
    sft = stage_config(cfg, "sft")
    assert (sft.output_dir, sft.model, sft.train_data, sft.lr) == ("r/sft", "r/base", "r/task/sft_train.jsonl", 1e-3)
    assert cfg.sft.output_dir == "runs/sentiment/sft", "the section itself is never mutated"
    ppo = stage_config(cfg, "ppo")
    assert (ppo.model, ppo.reward_model, ppo.train_prompts) == ("r/sft", "r/reward", "r/task/rl_prompts_train.jsonl")
    assert stage_config(cfg, "dpo").train_data == "r/prefs/train.jsonl"
    assert stage_config(cfg, "reward").gold_eval_data == "r/prefs/gold_eval.jsonl"
    assert stage_config(cfg, "rloo").algo == "rloo" and stage_config(cfg, "rloo").output_dir == "r/rloo"
    with pytest.raises(ConfigError, match="sft.model is set by the pipeline"):
        build_config(PipelineConfig, {"sft": {"model": "elsewhere"}})
    with pytest.raises(ConfigError, match="rloo.algo must be rloo"):
        build_config(PipelineConfig, {"rloo": {"algo": "ppo"}})
