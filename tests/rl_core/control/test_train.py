"""train_control end to end on tiny runs: every algorithm, reproducibility, resume, eval_only, errors."""

from __future__ import annotations

import dataclasses
import json
import math

import pytest
import torch

import tests.rl_core.control.envs  # noqa: F401  (registers the test envs)
from rl_core.advantages import gae
from rl_core.infra.config import ConfigError, UserError
from rl_core.control import train as train_mod
from rl_core.control.config import ControlConfig
from rl_core.control.train import returns_and_advantages, train_control
from rl_core.infra.runs import read_metrics


def tiny(tmp_path, name="run", **kw) -> ControlConfig:
    base = dict(env_id="CartPole-v1", output_dir=str(tmp_path / name), total_env_steps=1024, num_envs=2,
                n_steps=64, n_epochs=2, minibatch_size=64, hidden_sizes=[16, 16], eval_every=512,
                eval_episodes=2, checkpoint_every=512, tensorboard=False, progress=False, plot=False)
    return ControlConfig(**{**base, **kw})


def without_time(rows):
    return [{k: v for k, v in r.items() if not k.startswith("time/")} for r in rows]


def summary_without_time(s):
    s = {k: v for k, v in s.items() if not k.endswith("_s") and k != "evals"}
    return s


SMOKE = {  # (REINFORCE learns from complete episodes only: longer windows, more steps)
    "reinforce": dict(n_steps=256, n_epochs=1, minibatch_size=0, normalize_advantages=False, lr=1e-2,
                      total_env_steps=2048),
    "reinforce_baseline": dict(n_steps=256, n_epochs=1, minibatch_size=0, total_env_steps=2048),
    "a2c": dict(n_steps=16, n_epochs=1, minibatch_size=0, lr=7e-4),
    "ppo": dict(),
    "ppo_kl": dict(target_kl=0.001, kl_coef=0.5),
}


@pytest.mark.parametrize("algo", list(SMOKE))
def test_every_algorithm_runs_and_writes_its_outputs(tmp_path, algo):
    cfg = tiny(tmp_path, algo=algo, plot=algo == "ppo", tensorboard=algo == "a2c", **SMOKE[algo])
    torch.manual_seed(cfg.seed)
    summary = train_control(cfg)
    out = tmp_path / "run"
    assert (out / "checkpoint.pt").is_file() and list((out / "checkpoints").glob("step-*/state.pt"))
    assert json.loads((out / "summary.json").read_text())["env_steps"] == summary["env_steps"] >= cfg.total_env_steps
    # vector-env step calls: n_steps per rollout, reset-only NEXT_STEP steps included (SB3's count / num_envs)
    assert summary["vector_steps"] == summary["iterations"] * cfg.n_steps
    assert summary["vector_steps"] * cfg.num_envs >= summary["env_steps"]
    if algo == "ppo":
        assert (out / "learning_curve.png").stat().st_size > 1000
    if algo == "a2c":
        assert list((out / "tensorboard").iterdir())
    rows = read_metrics(out)
    train_rows = [r for r in rows if "loss/policy" in r]
    assert len(train_rows) >= 4
    for key in ["loss/policy", "policy/entropy", "policy/approxkl", "optim/grad_norm", "time/fps"]:
        assert all(math.isfinite(r[key]) for r in train_rows), key
    if algo != "reinforce":
        assert all(math.isfinite(r["loss/value"]) for r in train_rows)
        assert any(math.isfinite(r["value/explained_variance"]) for r in train_rows)
    if algo == "ppo":
        assert all(0.0 <= r["policy/clipfrac"] <= 1.0 for r in train_rows)
    if algo == "ppo_kl":  # the adaptive penalty moves off its initial value
        assert len({r["policy/kl_coef"] for r in train_rows}) > 1
    assert [r["eval/mean_return"] for r in rows if "eval/mean_return" in r] == \
        [e["mean_return"] for e in summary["evals"]]
    # parameters changed: the final policy is not the initial one
    ckpt = torch.load(out / "checkpoint.pt", weights_only=False)
    torch.manual_seed(cfg.seed)
    init = train_mod.build_agent(cfg, 4, {"kind": "discrete", "n": 2}).state_dict()
    assert any(not torch.equal(init[k], v) for k, v in ckpt["agent"].items())


def test_box_actions_with_normalisation(tmp_path):
    cfg = tiny(tmp_path, env_id="Pendulum-v1", norm_obs=True, norm_reward=True, total_env_steps=800,
               n_steps=100, eval_every=400, eval_episodes=1)
    summary = train_control(cfg)
    ckpt = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)
    assert ckpt["normalizer"]["obs_rms"]["count"] > 800  # statistics saved with the agent
    assert "log_std" in ckpt["agent"]
    assert summary["final_eval_mean_return"] < 0


def test_same_seed_same_metrics_and_another_seed_differs(tmp_path):
    kw = dict(vectorization="vector_entry_point", norm_obs=True, norm_reward=True)
    a = train_control(tiny(tmp_path, "a", **kw))
    b = train_control(tiny(tmp_path, "b", **kw))
    c = train_control(tiny(tmp_path, "c", seed=2, **kw))
    ra, rb, rc = (without_time(read_metrics(tmp_path / n)) for n in "abc")
    assert ra == rb
    assert summary_without_time(a) == summary_without_time(b)
    assert ra != rc and summary_without_time(a) != summary_without_time(c)


class Interrupt(Exception):
    pass


# CartPole: native batched env (NEXT_STEP autoreset, Fortran-ordered observations), Discrete;
# Pendulum: SyncVectorEnv (SAME_STEP), Box actions. Both with observation and reward normalisation.
@pytest.mark.parametrize("env_id,vectorization,total,die_at", [("CartPole-v1", "vector_entry_point", 1024, 7),
                                                                ("Pendulum-v1", "sync", 768, 6)])
def test_resume_equals_an_uninterrupted_run(tmp_path, monkeypatch, env_id, vectorization, total, die_at):
    kw = dict(env_id=env_id, vectorization=vectorization, norm_obs=True, norm_reward=True, total_env_steps=total,
              eval_every=256, checkpoint_every=512, keep_checkpoints=1)
    full = train_control(tiny(tmp_path, "full", **kw))

    # the same run, killed during an update after the checkpoint at 512 steps -- with metrics rows
    # written after that checkpoint, which the resumed run must drop
    calls = {"n": 0}
    real_update = train_mod.ppo_update

    def dying_update(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == die_at:
            raise Interrupt
        return real_update(*args, **kwargs)

    cfg = tiny(tmp_path, "resumed", **kw)
    monkeypatch.setattr(train_mod, "ppo_update", dying_update)
    with pytest.raises(Interrupt):
        train_control(cfg)
    monkeypatch.setattr(train_mod, "ppo_update", real_update)
    out = tmp_path / "resumed"
    assert not (out / "summary.json").exists()
    assert max(r["step"] for r in read_metrics(out)) > 512  # rows past the checkpoint, to be dropped
    resumed = train_control(cfg, resume=True)

    assert without_time(read_metrics(out)) == without_time(read_metrics(tmp_path / "full"))
    assert summary_without_time(resumed) == summary_without_time(full)
    a = torch.load(tmp_path / "full" / "checkpoint.pt", weights_only=False)
    b = torch.load(out / "checkpoint.pt", weights_only=False)
    assert all(torch.equal(a["agent"][k], b["agent"][k]) for k in a["agent"])


def test_eval_only_evaluates_a_saved_checkpoint(tmp_path):
    train_control(tiny(tmp_path, "trained"))
    run = tmp_path / "trained"
    for source in (run, run / "checkpoint.pt"):
        cfg = tiny(tmp_path, "eval", eval_only=True, checkpoint=str(source), eval_episodes=3)
        result = train_control(cfg)
        assert result["episodes"] == 3 and result["trained_env_steps"] >= 1024
        assert result["eval_mean_return"] > 0
        assert json.loads((tmp_path / "eval" / "summary.json").read_text())["eval_mean_return"] == \
            result["eval_mean_return"]
    with pytest.raises(UserError, match="checkpoint not found"):
        train_control(tiny(tmp_path, "eval", eval_only=True, checkpoint=str(tmp_path / "nothing.pt")))
    with pytest.raises(UserError, match="trained on CartPole-v1"):
        train_control(tiny(tmp_path, "eval", env_id="Acrobot-v1", eval_only=True, checkpoint=str(run)))


def test_unsupported_action_space_and_unknown_env_are_one_line_user_errors(tmp_path):
    with pytest.raises(UserError, match="unsupported action space") as e:
        train_control(tiny(tmp_path, env_id="RlhfTest/MultiDiscrete-v0"))
    assert "\n" not in str(e.value)
    with pytest.raises(UserError, match="cannot make environment 'CartPol-v1'") as e:
        train_control(tiny(tmp_path, env_id="CartPol-v1"))
    assert "\n" not in str(e.value)


def test_config_validation():
    with pytest.raises(ConfigError, match="stop_on_solve needs solve_threshold"):
        ControlConfig(stop_on_solve=True)
    with pytest.raises(ConfigError, match="eval_only needs checkpoint"):
        ControlConfig(eval_only=True)
    with pytest.raises(ConfigError, match="gamma"):
        ControlConfig(gamma=1.5)
    assert ControlConfig(num_envs=4, n_steps=32).batch_size == 128
    assert ControlConfig(algo="ppo_kl").penalty_target_kl == 0.01


def _synthetic_rollout():
    """Two envs x 6 steps: env 0 terminates after step 1 and is truncated after step 4; env 1 never
    ends inside the window."""
    g = torch.Generator().manual_seed(0)
    rewards = torch.rand(2, 6, generator=g)
    values = torch.rand(2, 6, generator=g)
    next_values = torch.rand(2, 6, generator=g)
    terminated = torch.zeros(2, 6, dtype=torch.bool)
    truncated = torch.zeros(2, 6, dtype=torch.bool)
    terminated[0, 1] = True
    truncated[0, 4] = True
    done = terminated | truncated
    # inside an episode V(s_{t+1}) is the next step's value; at an end it is V(final obs)
    next_values[:, :-1] = torch.where(done[:, :-1], next_values[:, :-1], values[:, 1:])
    return {"rewards": rewards, "values": values, "next_values": next_values, "terminated": terminated,
            "truncated": truncated, "done": terminated | truncated, "mask": torch.ones(2, 6, dtype=torch.bool)}


def test_reinforce_uses_complete_episodes_only():
    ro = _synthetic_rollout()
    adv, ret, mask = returns_and_advantages(ControlConfig(algo="reinforce", gamma=0.9), ro)
    assert mask[0].tolist() == [True] * 5 + [False] and not mask[1].any()
    r = ro["rewards"][0]
    assert float(ret[0, 0]) == pytest.approx(float(r[0] + 0.9 * r[1]))
    assert float(ret[0, 2]) == pytest.approx(float(r[2] + 0.9 * r[3] + 0.81 * r[4]))  # truncation ends it
    assert torch.equal(adv, ret)


def test_reinforce_baseline_is_bootstrapped_reward_to_go_minus_v_and_equals_gae_lambda_1():
    ro = _synthetic_rollout()
    cfg = ControlConfig(algo="reinforce_baseline", gamma=0.9)
    adv, ret, mask = returns_and_advantages(cfg, ro)
    assert mask.all()
    r, nv = ro["rewards"][0], ro["next_values"][0]
    assert float(ret[0, 3]) == pytest.approx(float(r[3] + 0.9 * (r[4] + 0.9 * nv[4])))  # bootstrapped at truncation
    assert float(ret[0, 5]) == pytest.approx(float(r[5] + 0.9 * nv[5]))  # and at the end of the window
    gae_adv, gae_ret = gae(ro["rewards"], ro["values"], ro["next_values"], ro["terminated"], ro["done"], 0.9, 1.0)
    torch.testing.assert_close(ret, gae_ret)
    torch.testing.assert_close(adv, gae_adv)
    a2c = returns_and_advantages(dataclasses.replace(cfg, algo="a2c", lam=0.7), ro)
    torch.testing.assert_close(a2c[0], gae(ro["rewards"], ro["values"], ro["next_values"], ro["terminated"],
                                            ro["done"], 0.9, 0.7)[0])
