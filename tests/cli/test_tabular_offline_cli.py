"""`rlhf tabular` and `rlhf offline` end to end through the CLI on tiny configs, and their one-line errors."""

from __future__ import annotations

import argparse
import json
import warnings
from pathlib import Path

import numpy as np
import pytest

from cli.main import main

ROOT = Path(__file__).resolve().parents[2]
TABULAR_SMOKE = str(ROOT / "configs" / "tabular" / "smoke.yaml")
OFFLINE_SMOKE = str(ROOT / "configs" / "offline" / "smoke.yaml")
CONTROL_SMOKE = str(ROOT / "configs" / "control" / "smoke.yaml")


def last_error_line(capsys) -> str:
    return capsys.readouterr().err.strip().splitlines()[-1]


def test_tabular_smoke_run(tmp_path):
    out = tmp_path / "tab"
    assert main(["tabular", "--config", TABULAR_SMOKE, "--output_dir", str(out)]) == 0
    for name in ("config.yaml", "summary.json", "tables.npz", "error_vs_samples.png"):
        assert (out / name).is_file(), name
    summary = json.loads((out / "summary.json").read_text())
    vi = summary["dp"]["value_iteration"]
    assert vi["max_abs_diff_vs_policy_iteration"] < 1e-6 and vi["linear_solve_of_its_policy_max_abs_diff"] < 1e-6
    assert summary["dp"]["policy_evaluation"]["max_abs_diff_vs_linear_solve"] < 1e-6
    assert summary["control"]["q_learning"]["optimal"] and summary["control"]["sarsa"]["optimal"]
    assert [r["episodes"] for r in summary["evaluation"]["td0"]["curve"]] == [10, 50]
    tables = np.load(out / "tables.npz")
    assert tables["Q_q_learning"].shape == (16, 4) and tables["V_star"][0] == pytest.approx(0.99**5)


@pytest.mark.parametrize("flags,message", [
    (["--env_id", "NoSuchEnv-v0"], "cannot make environment 'NoSuchEnv-v0'"),
    (["--env_id", "CartPole-v1", "--is_slippery", "null"], "tabular methods need Discrete states and actions"),
    (["--env_id", "Taxi-v4", "--is_slippery", "true"], "does not accept"),
    (["--methods", "q_lerning"], "did you mean 'q_learning'"),
    (["--gamma", "1.5"], "gamma must be in"),
])
def test_tabular_user_errors_are_one_line_exit_2(tmp_path, capsys, flags, message):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        code = main(["tabular", "--config", TABULAR_SMOKE, "--output_dir", str(tmp_path / "r"), *flags])
    line = last_error_line(capsys)
    assert code == 2 and line.startswith("error: ") and message in line, line


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A tiny `rlhf control` PPO run, then a data set of its episodes and random ones."""
    root = tmp_path_factory.mktemp("offline_cli")
    assert main(["control", "--config", CONTROL_SMOKE, "--output_dir", str(root / "ppo"),
                 "--total_env_steps", "512", "--checkpoint_every", "0"]) == 0
    assert main(["offline", "--mode", "collect", "--sources", f"{root / 'ppo'},random", "--source_episodes", "3,5",
                 "--datasets_dir", str(root / "datasets"), "--dataset", "cartpole/smoke-v0",
                 "--output_dir", str(root / "collect")]) == 0
    return root


def test_offline_collect_records_each_source(recorded):
    summary = json.loads((recorded / "collect" / "summary.json").read_text())
    assert [s["episodes"] for s in summary["sources"]] == [3, 5] and summary["episodes"] == 8
    assert summary["sources"][1]["source"] == "random"
    assert (recorded / "datasets" / "cartpole" / "smoke-v0").is_dir()


@pytest.mark.parametrize("algo", ["bc", "iql", "cql"])
def test_offline_train_each_algo(recorded, algo):
    out = recorded / f"train_{algo}"
    assert main(["offline", "--config", OFFLINE_SMOKE, "--algo", algo, "--datasets_dir", str(recorded / "datasets"),
                 "--output_dir", str(out)]) == 0
    for name in ("config.yaml", "metrics.jsonl", "summary.json", "checkpoint.pt", "learning_curve.png"):
        assert (out / name).is_file(), name
    summary = json.loads((out / "summary.json").read_text())
    assert summary["algo"] == algo and summary["steps"] == 50 and [e["step"] for e in summary["evals"]] == [25, 50]
    assert summary["dataset_episodes"] == 8


def test_offline_user_errors_are_one_line_exit_2(recorded, tmp_path, capsys):
    data = ["--datasets_dir", str(recorded / "datasets")]
    cases = [
        (["--dataset", "cartpole/none-v0", *data], "no data set 'cartpole/none-v0'"),
        (["--dataset", "nonsense", *data], "dataset must be a Minari id"),
        (["--env_id", "Acrobot-v1", *data], "does not match"),
        (["--algo", "dqn", *data], "algo"),
        (["--mode", "collect", "--env_id", "NoSuchEnv-v0", "--dataset", "x/y-v0", *data],
         "cannot make environment 'NoSuchEnv-v0'"),
        (["--mode", "collect", "--sources", "random,random", "--source_episodes", "3", *data],
         "source_episodes needs one count per source"),
        (["--mode", "collect", "--sources", str(tmp_path / "missing"), "--dataset", "x/y-v0", *data],
         "no such checkpoint"),
        (["--mode", "collect", "--env_id", "Acrobot-v1", "--sources", str(recorded / "ppo"), "--dataset", "x/y-v0",
          *data], "was trained on CartPole-v1"),
    ]
    for i, (flags, message) in enumerate(cases):
        capsys.readouterr()
        code = main(["offline", "--config", OFFLINE_SMOKE, "--output_dir", str(tmp_path / f"r{i}"), *flags])
        line = last_error_line(capsys)
        assert code == 2 and line.startswith("error: ") and message in line, (flags, line)


def test_offline_on_box_actions_bc_trains_and_cql_is_refused(tmp_path, capsys):
    """Pendulum (continuous): behaviour cloning runs; CQL (discrete here) is a one-line error."""
    d = str(tmp_path / "datasets")
    assert main(["offline", "--mode", "collect", "--env_id", "Pendulum-v1", "--sources", "random",
                 "--source_episodes", "2", "--datasets_dir", d, "--dataset", "pendulum/random-v0",
                 "--output_dir", str(tmp_path / "c")]) == 0
    common = ["offline", "--config", OFFLINE_SMOKE, "--env_id", "Pendulum-v1", "--datasets_dir", d,
              "--dataset", "pendulum/random-v0", "--steps", "20", "--eval_every", "0"]
    assert main([*common, "--algo", "bc", "--output_dir", str(tmp_path / "bc")]) == 0
    capsys.readouterr()
    assert main([*common, "--algo", "cql", "--output_dir", str(tmp_path / "cql")]) == 2
    assert "needs a Discrete action space" in last_error_line(capsys)


@pytest.mark.parametrize("command", ["tabular", "offline"])
def test_help_lists_the_fields(command, capsys):
    with pytest.raises(SystemExit) as e:
        main([command, "--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    assert "--gamma" in text and ("--eval_policy" in text if command == "tabular" else "--expectile" in text)


@pytest.mark.parametrize("path", sorted((ROOT / "configs" / "tabular").glob("*.yaml"))
                         + sorted((ROOT / "configs" / "offline").glob("*.yaml")), ids=lambda p: p.name)
def test_shipped_configs_resolve(path):
    from cli.config import resolve_config
    from cli.main import COMMANDS, _import

    cls = _import(COMMANDS[path.parent.name].config)
    assert resolve_config(cls, str(path), argparse.Namespace()).output_dir
