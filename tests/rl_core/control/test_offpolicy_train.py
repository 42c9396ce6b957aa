"""DQN, DDPG, TD3, SAC, TRPO and NPG end to end on tiny runs: outputs, metrics, kill-and-resume bit-identical
(replay buffer and RNGs included), one-line errors for impossible action spaces and NaN environments."""

from __future__ import annotations

import math
import sys

import pytest
import torch

import tests.rl_core.control.envs  # noqa: F401  (registers the test envs)
from rl_core.control import offpolicy_train as off_mod
from rl_core.control import train as train_mod
from rl_core.control.config import ControlConfig
from rl_core.control.train import train_control
from rl_core.infra.config import ConfigError, UserError
from rl_core.infra.runs import read_metrics
from tests.rl_core.control.test_train import Interrupt, summary_without_time, without_time


def tiny(tmp_path, name="run", **kw) -> ControlConfig:
    base = dict(output_dir=str(tmp_path / name), total_env_steps=600, num_envs=1, hidden_sizes=[16, 16],
                eval_every=300, eval_episodes=2, checkpoint_every=300, tensorboard=False, progress=False,
                plot=False, learning_starts=100, minibatch_size=32, max_grad_norm=None, log_every=100)
    return ControlConfig(**{**base, **kw})


ALGOS = {"dqn": "CartPole-v1", "ddpg": "Pendulum-v1", "td3": "Pendulum-v1", "sac": "Pendulum-v1",
         "trpo": "CartPole-v1", "npg": "Pendulum-v1"}
ON_POLICY_TINY = dict(num_envs=2, n_steps=64, n_epochs=2, minibatch_size=64)


@pytest.mark.parametrize("algo", list(ALGOS))
def test_every_new_algorithm_runs_learns_and_writes_its_outputs(tmp_path, algo):
    extra = ON_POLICY_TINY if algo in ("trpo", "npg") else {}
    cfg = tiny(tmp_path, env_id=ALGOS[algo], algo=algo, plot=algo == "sac", **extra)
    summary = train_control(cfg)
    out = tmp_path / "run"
    assert (out / "checkpoint.pt").is_file() and summary["env_steps"] >= 600
    if algo == "sac":
        assert (out / "learning_curve.png").stat().st_size > 1000
    rows = [r for r in read_metrics(out) if "loss/value" in r]
    assert len(rows) >= 3
    assert all(math.isfinite(r["loss/value"]) for r in rows)
    if algo != "dqn":
        assert all(math.isfinite(r["loss/policy"]) for r in rows)
    if algo == "sac":
        alphas = [r["policy/alpha"] for r in rows]
        assert alphas[-1] < alphas[0] <= 1.0  # the temperature is learned
    if algo == "trpo":
        assert all(r["policy/approxkl"] <= 0.01 + 1e-9 for r in rows)  # the trust region holds
    ckpt = torch.load(out / "checkpoint.pt", weights_only=False)
    torch.manual_seed(cfg.seed)
    if algo in ("trpo", "npg"):
        spec = ckpt["action_spec"]
        init = train_mod.build_agent(cfg, ckpt["obs_dim"], spec).state_dict()
    else:
        init = off_mod.build_offpolicy_nets(cfg, ckpt["obs_dim"], ckpt["action_spec"])["acting"].state_dict()
    assert any(not torch.equal(init[k], v) for k, v in ckpt["agent"].items())  # parameters changed
    ev = train_control(tiny(tmp_path, "eval", env_id=ALGOS[algo], algo=algo, eval_only=True, checkpoint=str(out),
                            **extra))
    assert ev["algo"] == algo and ev["episodes"] == 2


def test_dqn_double_q_and_hard_target_run(tmp_path):
    summary = train_control(tiny(tmp_path, env_id="CartPole-v1", algo="dqn", double_q=True, tau=1.0,
                                 target_update_interval=50, vectorization="vector_entry_point", num_envs=4))
    assert summary["env_steps"] >= 600
    # NEXT_STEP: the reset-only steps are vector-env calls but not transitions
    assert summary["vector_steps"] * 4 > summary["env_steps"]


# one test per family: value-based (dqn, native NEXT_STEP CartPole with 2 envs), deterministic actor-critic
# (td3), stochastic actor-critic (sac, SAME_STEP Pendulum), trust region (trpo)
@pytest.mark.parametrize("algo,env_id,update_fn,kw", [
    ("dqn", "CartPole-v1", "dqn_update", dict(vectorization="vector_entry_point", num_envs=2, train_freq=2,
                                              gradient_steps=2, tau=1.0, target_update_interval=20)),
    ("td3", "Pendulum-v1", "deterministic_update", {}),
    ("sac", "Pendulum-v1", "sac_update", {}),
    ("trpo", "CartPole-v1", "trust_region_update", ON_POLICY_TINY),
])
def test_resume_equals_an_uninterrupted_run(tmp_path, monkeypatch, algo, env_id, update_fn, kw):
    kw = dict(env_id=env_id, algo=algo, total_env_steps=700, eval_every=200, checkpoint_every=400,
              keep_checkpoints=1, **kw)
    full = train_control(tiny(tmp_path, "full", **kw))
    mod = train_mod if algo == "trpo" else off_mod
    real = getattr(mod, update_fn)
    calls = {"n": 0}
    die_at = {"trpo": 6, "dqn": 250}.get(algo, 520)  # an update after the checkpoint at 400 env steps and a row

    def dying(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == die_at:
            raise Interrupt
        return real(*args, **kwargs)

    cfg = tiny(tmp_path, "resumed", **kw)
    monkeypatch.setattr(mod, update_fn, dying)
    with pytest.raises(Interrupt):
        train_control(cfg)
    monkeypatch.setattr(mod, update_fn, real)
    out = tmp_path / "resumed"
    assert not (out / "summary.json").exists()
    assert max(r["step"] for r in read_metrics(out)) > 400  # rows past the checkpoint, to be dropped
    resumed = train_control(cfg, resume=True)
    assert without_time(read_metrics(out)) == without_time(read_metrics(tmp_path / "full"))
    assert summary_without_time(resumed) == summary_without_time(full)
    a = torch.load(tmp_path / "full" / "checkpoint.pt", weights_only=False)
    b = torch.load(out / "checkpoint.pt", weights_only=False)
    assert all(torch.equal(a["agent"][k], b["agent"][k]) for k in a["agent"])
    if algo != "trpo":
        assert all(torch.equal(a["replay"][k], b["replay"][k]) for k in ("obs", "actions", "rewards"))


@pytest.mark.parametrize("algo,env_id,message", [
    ("dqn", "Pendulum-v1", "--algo dqn needs a Discrete action space"),
    ("sac", "CartPole-v1", "--algo sac needs a Box (continuous) action space"),
    ("td3", "CartPole-v1", "--algo td3 needs a Box"),
    ("ddpg", "CartPole-v1", "--algo ddpg needs a Box"),
])
def test_action_space_an_algorithm_cannot_take_is_one_line(tmp_path, algo, env_id, message):
    with pytest.raises(UserError, match=message.replace("(", r"\(").replace(")", r"\)")) as e:
        train_control(tiny(tmp_path, env_id=env_id, algo=algo))
    assert "\n" not in str(e.value)


def test_off_policy_refuses_normalisation():
    with pytest.raises(ConfigError, match="norm_obs and norm_reward"):
        ControlConfig(algo="sac", norm_obs=True)


@pytest.mark.parametrize("algo,env_id,kw", [
    ("ppo", "RlhfTest/NaN-v0", dict(num_envs=2, n_steps=16, n_epochs=1, minibatch_size=32, max_grad_norm=0.5)),
    ("dqn", "RlhfTest/NaN-v0", {}),
    ("sac", "RlhfTest/NaNBox-v0", {}),
])
def test_an_environment_returning_nan_stops_the_run_and_is_named(tmp_path, capsys, algo, env_id, kw):
    cfg = tiny(tmp_path, env_id=env_id, algo=algo, total_env_steps=5000, learning_starts=20, **kw)
    with pytest.raises(UserError) as e:
        train_control(cfg)
    message = str(e.value)
    assert "\n" not in message
    assert "10 non-finite " in message and "updates in a row" in message
    assert f"the environment {env_id} returned non-finite observations or rewards" in message
    assert "warning: control: non-finite" in capsys.readouterr().err  # the first nine were skipped, with a word


def test_user_environment_module_colon_id(tmp_path, monkeypatch):
    (tmp_path / "my_rlhf_envs.py").write_text(
        "import gymnasium as gym\n"
        "from gymnasium.envs.classic_control.cartpole import CartPoleEnv\n"
        "class MyEnv(CartPoleEnv):\n"
        "    pass\n"
        "gym.register(id='MyEnv-v0', entry_point='my_rlhf_envs:MyEnv', max_episode_steps=50)\n")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p not in ("", str(tmp_path))])
    summary = train_control(tiny(tmp_path, env_id="my_rlhf_envs:MyEnv-v0", algo="ppo", **ON_POLICY_TINY,
                                 total_env_steps=256, eval_every=128, checkpoint_every=128))
    assert summary["env_id"] == "my_rlhf_envs:MyEnv-v0"
    assert max(e["mean_return"] for e in summary["evals"]) <= 50  # its own time limit: it was this env
    with pytest.raises(UserError, match="cannot make environment 'no_such_module_x:MyEnv-v0'") as e:
        train_control(tiny(tmp_path, "r2", env_id="no_such_module_x:MyEnv-v0"))
    assert "\n" not in str(e.value)


def _subnormal_adam_run(flush: bool) -> tuple[list[torch.Tensor], float]:
    """Fused Adam on a parameter whose second half gets zero gradients (a dead unit): its moments decay
    geometrically into the subnormal range. Returns the final weights and the subnormal share of the state."""
    from contextlib import nullcontext

    from rl_core.control.run import flush_denormals

    torch.manual_seed(0)
    w = torch.nn.Parameter(torch.randn(256))
    opt = torch.optim.Adam([w], lr=2.3e-3, eps=1e-8, fused=True)
    live = torch.arange(256) < 128
    with flush_denormals() if flush else nullcontext():
        for step in range(1500):
            w.grad = torch.where(live, torch.randn(256), 0.0) if step < 1000 else torch.zeros(256)
            if step < 20:  # the dead half learned something first, so its moments start non-zero
                w.grad = torch.randn(256)
            opt.step()
    state = opt.state[w]
    tiny = torch.finfo(torch.float32).tiny
    moments = torch.cat([state["exp_avg"], state["exp_avg_sq"]])
    return [w.detach().clone(), state["exp_avg"].clone()], float(((moments != 0) & (moments.abs() < tiny)).float().mean())


def test_flush_denormals_keeps_the_weights_and_restores_the_mode():
    from rl_core.control.run import flush_denormals

    (w_ieee, m_ieee), subnormal_ieee = _subnormal_adam_run(flush=False)
    (w_flush, m_flush), subnormal_flush = _subnormal_adam_run(flush=True)
    assert subnormal_ieee > 0.1  # the IEEE run does hit the slow path this context avoids
    assert subnormal_flush == 0.0
    assert torch.equal(w_ieee, w_flush)  # the updates the flushed values fed were below the weights' ulp
    assert not torch.equal(m_ieee, m_flush)  # (the moments themselves did differ)
    tiny = torch.tensor([1e-40])
    assert (tiny * 1.0).item() != 0.0  # mode restored after the context
    with flush_denormals():
        assert (tiny * 1.0).item() == 0.0
    assert (tiny * 1.0).item() != 0.0
