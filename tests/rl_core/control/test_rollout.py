"""Rollouts across Gymnasium 1.x autoreset: every stored transition, reward, flag and next_value is
checked against the closed form of a counting env, in both NEXT_STEP and SAME_STEP modes; GAE on
the rollout is checked against a per-episode loop written here."""

from __future__ import annotations

import functools

import gymnasium as gym
import numpy as np
import pytest
import torch

from rl_core.advantages import gae
from rl_core.control.agents import ActorCritic, action_spec
from rl_core.control.rollout import (
    Normalizer,
    RolloutCollector,
    RunningMeanStd,
    evaluate_episodes,
    make_vec_env,
)
from tests.rl_core.control.envs import TERMINATE_AT, TRUNCATE_AT

COUNT = "RlhfTest/Count-v0"


class ProbeAgent:
    """Always action 0; ``V(obs) = 100 * episode + t``, so a next_value names the observation it
    was computed from."""

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        return obs[:, 0] * 100 + obs[:, 1]

    def rollout_sampler(self, generator, n_steps, n_envs):
        return lambda t, obs: np.zeros(len(obs), np.int64)

    def evaluate(self, obs, actions):
        n = obs.shape[0]
        return torch.zeros(n), torch.zeros(n), self.value(obs)


def count_envs(mode: str, n: int = 2):
    autoreset = {"next_step": gym.vector.AutoresetMode.NEXT_STEP, "same_step": gym.vector.AutoresetMode.SAME_STEP}
    return gym.vector.SyncVectorEnv([functools.partial(gym.make, COUNT) for _ in range(n)],
                                    autoreset_mode=autoreset[mode])


def collector_for(envs, obs_dim=2):
    spec = action_spec(envs.single_action_space)
    normalizer = Normalizer(obs_dim, envs.num_envs, norm_obs=False, norm_reward=False, gamma=0.9)
    return RolloutCollector(envs, spec, normalizer, seed=0)


def expected_transitions(count: int) -> list[tuple[int, int, float, bool, bool]]:
    """(episode, t, reward, terminated, truncated) of the first ``count`` transitions of one env."""
    out, ep = [], 1
    while len(out) < count:
        length = TERMINATE_AT if ep % 2 == 1 else TRUNCATE_AT
        for t in range(length):
            last = t + 1 == length
            out.append((ep, t, 10.0 * ep + t + 1, last and ep % 2 == 1, last and ep % 2 == 0))
        ep += 1
    return out[:count]


@pytest.mark.parametrize("mode", ["next_step", "same_step"])
def test_transitions_never_cross_an_episode_boundary(mode):
    envs = count_envs(mode)
    collector = collector_for(envs)
    assert collector.mode == mode
    windows = [collector.collect(ProbeAgent(), 13) for _ in range(2)]  # two windows: continuity across them
    for i in range(envs.num_envs):
        real = []
        for ro in windows:
            mask = ro["mask"][i]
            for t in np.flatnonzero(mask.numpy()):
                ep, s = (int(x) for x in ro["obs"][i, t])
                real.append((ep, s, float(ro["rewards"][i, t]), bool(ro["terminated"][i, t]),
                             bool(ro["truncated"][i, t])))
                assert bool(ro["done"][i, t]) == (real[-1][3] or real[-1][4])
                if not real[-1][3]:
                    # V(true s_{t+1}): after a truncation, the final observation, never the reset one
                    assert float(ro["next_values"][i, t]) == 100 * ep + s + 1
            # NEXT_STEP: exactly the slot after each episode end is a masked reset step
            done = ro["done"][i].numpy()
            if mode == "next_step":
                assert not mask.numpy()[1:][done[:-1]].any()
                assert mask.numpy()[1:][~done[:-1]].all()
            else:
                assert mask.all()
        assert real == expected_transitions(len(real))
        n_masked = sum(int((~ro["mask"][i]).sum()) for ro in windows)
        assert len(real) + n_masked == 26
    returns = sum((ro["episode_returns"] for ro in windows), [])
    assert returns[:2] == [11 + 12 + 13] * 2  # both envs end episode 1 on the same step
    assert returns[2:4] == [21 + 22 + 23 + 24 + 25] * 2
    assert sum(ro["env_steps"] for ro in windows) == int(sum(ro["mask"].sum() for ro in windows))


@pytest.mark.parametrize("mode", ["next_step", "same_step"])
@pytest.mark.parametrize("gamma,lam", [(0.9, 0.8), (1.0, 1.0), (0.99, 0.0)])
def test_gae_on_a_rollout_matches_a_per_episode_loop(mode, gamma, lam):
    envs = count_envs(mode, n=3)
    collector = collector_for(envs)
    collector.collect(ProbeAgent(), 4)  # start the window mid-episode
    ro = collector.collect(ProbeAgent(), 17)
    adv, ret = gae(ro["rewards"], ro["values"], ro["next_values"], ro["terminated"], ro["done"], gamma, lam,
                   mask=ro["mask"])

    def V(ep, s):
        return 100.0 * ep + s

    T = ro["mask"].shape[1]
    for i in range(3):
        for t in range(T):
            if not ro["mask"][i, t]:
                assert adv[i, t] == 0
                continue
            # naive: walk forward inside this episode and this window, from the closed form only
            ep, s = (int(x) for x in ro["obs"][i, t])
            length = TERMINATE_AT if ep % 2 == 1 else TRUNCATE_AT
            a, k = 0.0, 0
            while True:
                terminal = ep % 2 == 1 and s + k + 1 == length
                delta = (10.0 * ep + s + k + 1) + (0.0 if terminal else gamma * V(ep, s + k + 1)) - V(ep, s + k)
                a += (gamma * lam) ** k * delta
                if s + k + 1 == length or t + k + 1 == T:
                    break
                k += 1
            assert float(adv[i, t]) == pytest.approx(a, rel=1e-5, abs=1e-3)
            assert float(ret[i, t]) == pytest.approx(a + V(ep, s), rel=1e-5, abs=1e-3)


def test_native_cartpole_vector_env_masks_the_reset_step():
    envs = make_vec_env("CartPole-v1", 4, "vector_entry_point")
    collector = collector_for(envs, obs_dim=4)
    assert collector.mode == "next_step"
    agent = ActorCritic(4, {"kind": "discrete", "n": 2}, [8])
    ro = collector.collect(agent, 200, torch.Generator().manual_seed(0))
    done, mask = ro["done"].numpy(), ro["mask"].numpy()
    assert done.sum() > 10
    assert not mask[:, 1:][done[:, :-1]].any() and mask[:, 1:][~done[:, :-1]].all()
    # the ending step bootstraps from the value of the slot after it: the true final observation
    i, t = np.argwhere(done[:, :-1])[0]
    assert ro["next_values"][i, t] == ro["values"][i, t + 1]
    assert ro["env_steps"] == int(mask.sum()) == 800 - int(done[:, :-1].sum()) - int((~mask[:, 0]).sum())
    assert len(ro["episode_returns"]) == int(done.sum())
    assert all(r == length for r, length in zip(ro["episode_returns"], ro["episode_lengths"]))


def test_sync_cartpole_vector_env_makes_every_step_a_transition():
    """``sync`` (SyncVectorEnv in SAME_STEP): no reset slots, so N x T slots are N x T env steps, as in SB3's
    VecEnv; an ending slot bootstraps from V(final_obs), not from the next slot's reset observation."""
    envs = make_vec_env("CartPole-v1", 4, "sync")
    collector = collector_for(envs, obs_dim=4)
    assert collector.mode == "same_step"
    agent = ActorCritic(4, {"kind": "discrete", "n": 2}, [8])
    ro = collector.collect(agent, 200, torch.Generator().manual_seed(0))
    done = ro["done"].numpy()
    assert done.sum() > 10 and ro["mask"].all() and ro["env_steps"] == 800
    assert (ro["truncated"] | ro["terminated"]).sum() == int(done.sum()) == len(ro["episode_returns"])
    for i, t in np.argwhere(done[:, :-1]):
        assert ro["next_values"][i, t] != ro["values"][i, t + 1]
    assert sum(ro["episode_lengths"]) <= 800


def test_box_actions_are_stored_unclipped_and_stepped_clipped():
    envs = make_vec_env("RlhfTest/Box-v0", 2)
    spec = action_spec(envs.single_action_space)
    agent = ActorCritic(3, spec, [8], log_std_init=1.0)  # std e >> the bound 0.1
    collector = collector_for(envs, obs_dim=3)
    ro = collector.collect(agent, 20, torch.Generator().manual_seed(0))
    stored = ro["actions"]
    assert stored.shape == (2, 20, 1)
    assert (stored.abs() > 0.1).float().mean() > 0.5
    for i in range(2):
        received = np.stack(envs.envs[i].unwrapped.received)
        np.testing.assert_allclose(received, np.clip(stored[i].numpy(), -0.1, 0.1))
    # the stored log-probs are those of the unclipped actions
    logprobs, _, _ = agent.evaluate(ro["obs"].flatten(0, 1), stored.flatten(0, 1))
    torch.testing.assert_close(logprobs, ro["logprobs"].flatten())


def test_evaluate_episodes_runs_one_episode_per_sub_env_and_is_seeded():
    envs = make_vec_env(COUNT, 3)
    returns, lengths = evaluate_episodes(lambda obs: np.zeros(len(obs), np.int64), envs, seed=0)
    assert returns == [36.0, 36.0, 36.0] and lengths == [3, 3, 3]
    cart = make_vec_env("CartPole-v1", 4, "vector_entry_point")
    policy = lambda obs: (obs[:, 2] > 0).astype(np.int64)  # noqa: E731
    first = evaluate_episodes(policy, cart, seed=7)
    assert evaluate_episodes(policy, cart, seed=7) == first  # the seed fixes the episodes
    assert evaluate_episodes(policy, cart, seed=8) != first


def test_running_mean_std_matches_numpy():
    rng = np.random.default_rng(0)
    chunks = [rng.normal(3.0, 2.0, size=(n, 3)) for n in (5, 1, 17, 40)]
    rms = RunningMeanStd((3,))
    for c in chunks:
        rms.update(c)
    data = np.concatenate(chunks)
    np.testing.assert_allclose(rms.mean, data.mean(0), rtol=1e-4)
    np.testing.assert_allclose(rms.var, data.var(0), rtol=1e-4)


def test_reward_scaling_uses_the_discounted_return_and_resets_it():
    norm = Normalizer(1, 2, norm_obs=False, norm_reward=True, gamma=0.5)
    ones, no = np.ones(2, bool), np.zeros(2, bool)
    norm.reward(np.array([1.0, 2.0]), no, ones)
    assert norm.discounted_return.tolist() == [1.0, 2.0]
    norm.reward(np.array([1.0, 2.0]), np.array([True, False]), ones)
    assert norm.discounted_return.tolist() == [0.0, 3.0]  # env 0 ended: its return restarts


def test_unknown_env_and_unsupported_spaces_are_user_errors():
    from rl_core.infra.config import UserError

    with pytest.raises(UserError, match="cannot make environment 'NoSuchEnv-v9'"):
        make_vec_env("NoSuchEnv-v9", 1)
    with pytest.raises(UserError, match="unsupported action space"):
        action_spec(gym.spaces.MultiDiscrete([2, 3]))
    with pytest.raises(UserError, match="vector entry point"):
        make_vec_env("Pendulum-v1", 2, "vector_entry_point")
