"""The hand-written log-probs and entropies of the actor-critics against torch.distributions."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from gymnasium import spaces

from rl_core.infra.config import UserError
from rl_core.control.agents import ActorCritic, action_spec, observation_dim


def test_categorical_logprobs_entropy_and_modes():
    torch.manual_seed(0)
    agent = ActorCritic(3, {"kind": "discrete", "n": 4}, [8, 8], ortho_init=False)
    obs = torch.randn(32, 3)
    actions, logprobs, values = agent.act(obs, torch.Generator().manual_seed(0))
    dist = torch.distributions.Categorical(logits=agent.actor(obs))
    torch.testing.assert_close(logprobs, dist.log_prob(actions))
    lp, ent, v = agent.evaluate(obs, actions)
    torch.testing.assert_close(lp, dist.log_prob(actions))
    torch.testing.assert_close(ent, dist.entropy())
    torch.testing.assert_close(v, values)
    greedy, _, _ = agent.act(obs, deterministic=True)
    assert torch.equal(greedy, dist.probs.argmax(-1))


def test_gaussian_logprobs_entropy_and_modes():
    torch.manual_seed(0)
    agent = ActorCritic(3, {"kind": "box", "dim": 2, "low": -np.ones(2), "high": np.ones(2)}, [8],
                        log_std_init=-0.3)
    obs = torch.randn(16, 3)
    actions, logprobs, _ = agent.act(obs, torch.Generator().manual_seed(0))
    mean = agent.actor(obs)
    dist = torch.distributions.Normal(mean, agent.log_std.exp())
    torch.testing.assert_close(logprobs, dist.log_prob(actions).sum(-1))
    lp, ent, _ = agent.evaluate(obs, actions * 5)  # far outside any bound: still the Gaussian density
    torch.testing.assert_close(lp, dist.log_prob(actions * 5).sum(-1))
    torch.testing.assert_close(ent, dist.entropy().sum(-1))
    mode, _, _ = agent.act(obs, deterministic=True)
    torch.testing.assert_close(mode, mean)


def test_orthogonal_init_and_policy_only_agent():
    agent = ActorCritic(4, {"kind": "discrete", "n": 2}, [64, 64], critic=False)
    assert agent.critic is None and agent.value(torch.zeros(1, 4)) is None
    w = agent.actor[0].weight  # [64, 4]: orthogonal columns, gain sqrt 2
    torch.testing.assert_close(w.T @ w, 2.0 * torch.eye(4), atol=1e-4, rtol=0)
    w = agent.actor[2].weight  # [64, 64]: orthogonal
    torch.testing.assert_close(w @ w.T, 2.0 * torch.eye(64), atol=1e-4, rtol=0)
    assert agent.actor[-1].weight.norm() < 0.05 and not agent.actor[0].bias.any()


def test_unsupported_spaces():
    with pytest.raises(UserError, match="unsupported action space"):
        action_spec(spaces.Tuple([spaces.Discrete(2), spaces.Discrete(2)]))
    with pytest.raises(UserError, match="unsupported action space"):
        action_spec(spaces.Box(-1, 1, (2, 2)))
    with pytest.raises(UserError, match="unsupported observation space"):
        observation_dim(spaces.Discrete(3))
    assert action_spec(spaces.Discrete(3)) == {"kind": "discrete", "n": 3}
    assert math.isclose(action_spec(spaces.Box(-2, 2, (1,)))["high"][0], 2.0)


def test_categorical_sampling_follows_the_policy():
    torch.manual_seed(0)
    agent = ActorCritic(3, {"kind": "discrete", "n": 3}, [8])
    torch.nn.init.normal_(agent.actor[-1].weight, std=1.0)
    obs = torch.randn(4, 3)
    actions, _, _ = agent.act(obs.repeat(5000, 1), torch.Generator().manual_seed(0))
    probs = torch.softmax(agent.actor(obs), -1).detach()
    freq = torch.stack([torch.bincount(actions[i::4], minlength=3) / 5000.0 for i in range(4)])
    assert (freq - probs).abs().max() < 0.03


@pytest.mark.parametrize("activation", ["tanh", "relu"])
def test_run_mlp_is_the_module_call_bit_for_bit_values_and_gradients(activation):
    from rl_core.control.agents import mlp, run_mlp

    torch.manual_seed(0)
    net = mlp([4, 64, 64, 3], activation, ortho_init=True, out_gain=0.01)
    for rows in (1, 2, 512):
        x = torch.randn(rows, 4)
        plain, fast = net(x), run_mlp(net, x)
        assert torch.equal(plain, fast)
        g_plain = torch.autograd.grad(plain.square().sum(), list(net.parameters()))
        g_fast = torch.autograd.grad(fast.square().sum(), list(net.parameters()))
        assert all(torch.equal(a, b) for a, b in zip(g_plain, g_fast))


@pytest.mark.parametrize("activation", ["tanh", "relu"])
def test_rollout_sampler_draws_what_act_draws(activation):
    """The numpy sampler of the rollout against :meth:`ActorCritic.act` (torch) from the same generator state:
    the same discrete actions (the uniforms drawn up front are the same stream as per-step draws) and, for a
    Gaussian, the same actions to float tolerance; the generator ends in the same state either way."""
    torch.manual_seed(0)
    n_steps, n_envs = 50, 3
    obs = torch.randn(n_steps, n_envs, 5)
    for spec in ({"kind": "discrete", "n": 4}, {"kind": "box", "dim": 2, "low": -np.ones(2), "high": np.ones(2)}):
        agent = ActorCritic(5, spec, [16, 16], activation, ortho_init=False, log_std_init=-0.5)
        g_torch, g_np = torch.Generator().manual_seed(7), torch.Generator().manual_seed(7)
        sample = agent.rollout_sampler(g_np, n_steps, n_envs)
        for t in range(n_steps):
            expected, _, _ = agent.act(obs[t], g_torch)
            got = sample(t, obs[t].numpy())
            if spec["kind"] == "discrete":
                assert got.dtype == np.int64 and np.array_equal(got, expected.numpy())
            else:
                np.testing.assert_allclose(got, expected.detach().numpy(), rtol=1e-5, atol=1e-6)
        assert torch.equal(g_torch.get_state(), g_np.get_state())
