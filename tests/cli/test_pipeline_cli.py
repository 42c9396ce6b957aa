"""`rlhf pipeline`, `rlhf report` and the shipped pipeline config through the CLI."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

from cli.main import main

REPO = Path(__file__).resolve().parents[2]
TINY = REPO / "tests" / "configs" / "pipeline_tiny.yaml"


def _statuses(run: Path) -> dict[str, str]:
    return {s["name"]: s["status"] for s in json.loads((run / "pipeline.json").read_text())["stages"]}


def test_cli_pipeline_resume_section_flags_and_report(tmp_path, capsys):
    run = tmp_path / "demo"
    base = ["pipeline", "--config", str(TINY), "--output_dir", str(run), "--run_ppo", "false", "--threads", "1"]
    # like `make demo`: --resume on a directory that does not exist yet runs every stage
    assert main([*base, "--resume"]) == 0
    assert set(_statuses(run).values()) == {"ran"} and "ppo" not in _statuses(run)
    err = capsys.readouterr().err
    assert "[pipeline 1/8] task: running" in err and "[pipeline 8/8] report" in err
    # the same command again refuses to clobber the run
    assert main(base) == 2
    # a second `make demo` skips every stage
    assert main([*base, "--resume"]) == 0
    assert {k for k, v in _statuses(run).items() if v != "skipped"} == {"report"}
    # a nested section flag changes one stage: it and what reads it re-run
    assert main([*base, "--resume", "--dpo.beta", "0.2"]) == 0
    s = _statuses(run)
    assert (s["sft"], s["reward"], s["dpo"], s["eval"]) == ("skipped", "skipped", "ran", "ran")
    assert "beta: 0.2" in (run / "dpo" / "config.yaml").read_text()
    # `rlhf report RUN_DIR` redraws the report from the files alone
    (run / "report.md").unlink()
    for png in (run / "figures").glob("*.png"):
        png.unlink()
    assert main(["report", str(run)]) == 0
    report = (run / "report.md").read_text()
    assert "![frontier](figures/frontier.png)" in report and (run / "figures" / "frontier.png").is_file()


def test_cli_pipeline_errors_are_one_line(tmp_path, capsys):
    assert main(["pipeline", "--output_dir", str(tmp_path / "r"), "--sft.model", "elsewhere"]) == 2
    assert capsys.readouterr().err.strip().splitlines()[-1].startswith("error: sft.model is set by the pipeline")
    assert main(["pipeline", "--output_dir", str(tmp_path / "r"), "--sft.lrr", "1"]) == 2
    assert "did you mean '--sft.lr'" in capsys.readouterr().err
    assert main(["report", str(tmp_path / "missing")]) == 2
    assert "does not exist" in capsys.readouterr().err


@pytest.mark.parametrize("path", ["configs/sentiment/pipeline.yaml", "tests/configs/pipeline_tiny.yaml"])
def test_pipeline_configs_resolve(path):
    from cli.config import resolve_config
    from rlhf.commands.pipeline import PipelineConfig

    cfg = resolve_config(PipelineConfig, str(REPO / path), argparse.Namespace())
    assert cfg.run_ppo and cfg.run_dpo
