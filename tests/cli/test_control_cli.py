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


def test_off_policy_algorithms_and_trpo_through_the_cli(tmp_path, capsys):
    tiny = ["--total_env_steps", "300", "--num_envs", "1", "--learning_starts", "100", "--minibatch_size", "32",
            "--eval_every", "150", "--checkpoint_every", "150", "--log_every", "100", "--max_grad_norm", "null"]
    for algo, env_id in [("sac", "Pendulum-v1"), ("dqn", "CartPole-v1"), ("trpo", "CartPole-v1")]:
        out = tmp_path / algo
        assert main(["control", "--config", SMOKE, "--algo", algo, "--env_id", env_id, "--output_dir", str(out),
                     *tiny]) == 0, algo
        summary = json.loads((out / "summary.json").read_text())
        assert summary["algo"] == algo and summary["env_steps"] >= 300
        assert (out / "learning_curve.png").is_file() and (out / "checkpoint.pt").is_file()
    # an action space the algorithm cannot take: one line, exit 2
    for algo, env_id, message in [("dqn", "Pendulum-v1", "needs a Discrete action space"),
                                  ("sac", "CartPole-v1", "needs a Box (continuous) action space")]:
        capsys.readouterr()
        code = main(["control", "--config", SMOKE, "--algo", algo, "--env_id", env_id, "--output_dir",
                     str(tmp_path / f"bad_{algo}"), *tiny])
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and err[-1].startswith("error: ") and message in err[-1], err[-1]


def test_user_environment_module_colon_id_through_the_cli(tmp_path, monkeypatch, capsys):
    (tmp_path / "my_cli_envs.py").write_text(
        "import gymnasium as gym\n"
        "gym.register(id='MyCliEnv-v0', entry_point='gymnasium.envs.classic_control.cartpole:CartPoleEnv',\n"
        "             max_episode_steps=30)\n")
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "run"
    assert main(["control", "--config", SMOKE, "--env_id", "my_cli_envs:MyCliEnv-v0", "--output_dir", str(out),
                 "--total_env_steps", "256", "--eval_every", "128", "--checkpoint_every", "128"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["env_id"] == "my_cli_envs:MyCliEnv-v0" and max(e["mean_return"] for e in summary["evals"]) <= 30
