"""`rlhf control` end to end through the CLI: a tiny run, refusing an existing run, resume, errors."""

from __future__ import annotations

import json
from pathlib import Path

from cli.main import main

ROOT = Path(__file__).resolve().parents[2]
SMOKE = str(ROOT / "configs" / "control" / "smoke.yaml")


def test_control_smoke_run_then_refuse_then_resume(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["control", "--config", SMOKE, "--output_dir", str(out), "--total_env_steps", "512"]) == 0
    for name in ("config.yaml", "metrics.jsonl", "summary.json", "checkpoint.pt", "learning_curve.png"):
        assert (out / name).is_file(), name
    summary = json.loads((out / "summary.json").read_text())
    assert summary["env_steps"] >= 512 and summary["algo"] == "ppo"

    capsys.readouterr()
    assert main(["control", "--config", SMOKE, "--output_dir", str(out), "--total_env_steps", "512"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("error: output_dir") and "already holds a run" in err[-1]

    # --resume of a finished run: nothing left to train, same summary
    assert main(["control", "--config", SMOKE, "--output_dir", str(out), "--total_env_steps", "512", "--resume"]) == 0
    again = json.loads((out / "summary.json").read_text())
    assert again["env_steps"] == summary["env_steps"] and again["evals"] == summary["evals"]

    # eval_only of the trained run, into its own directory
    ev = tmp_path / "eval"
    assert main(["control", "--config", SMOKE, "--output_dir", str(ev), "--eval_only", "--checkpoint", str(out),
                 "--eval_episodes", "2"]) == 0
    assert json.loads((ev / "summary.json").read_text())["episodes"] == 2


def test_control_user_errors_are_one_line_exit_2(tmp_path, capsys):
    cases = [
        (["--env_id", "NoSuchEnv-v0"], "cannot make environment 'NoSuchEnv-v0'"),
        (["--algo", "ppo2"], "algo"),
        (["--gamma", "2"], "gamma must be in"),
    ]
    for i, (flags, message) in enumerate(cases):
        capsys.readouterr()
        code = main(["control", "--config", SMOKE, "--output_dir", str(tmp_path / f"r{i}"), *flags])
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2, flags
        assert err[-1].startswith("error: ") and message in err[-1], (flags, err[-1])
