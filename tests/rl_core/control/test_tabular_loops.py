"""Tabular RL on Gymnasium's toy-text environments: exact DP agreement on every environment, the sample
loops (MC, TD(0), SARSA, Q-learning) against the exact values, and the one-line errors."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from rl_core import tabular as T
from rl_core.control import tabular as C
from rl_core.infra.config import UserError

GAMMA = 0.99


def tables(env_id, is_slippery=None, max_episode_steps=None):
    env = C.make_env(env_id, is_slippery, max_episode_steps)
    return env, C.transition_tables(env)


@pytest.mark.parametrize("env_id,is_slippery", C.TOY_TEXT)
def test_policy_iteration_value_iteration_and_linear_solve_agree(env_id, is_slippery):
    """Acceptance: PI, VI and the linear solve agree to 1e-6 on every toy-text environment."""
    _, t = tables(env_id, is_slippery)
    P, R = t["P"], t["R"]
    assert (P >= 0).all() and (P.sum(axis=2) <= 1 + 1e-12).all()
    pi_pi, V_pi, s_pi = T.policy_iteration(P, R, GAMMA)
    pi_vi, V_vi, s_vi = T.value_iteration(P, R, GAMMA)
    assert s_pi["converged"] and s_vi["converged"]
    V_lin = T.evaluate_exact(pi_vi, P, R, GAMMA)  # the linear solve of VI's greedy policy
    V_iter, _ = T.policy_evaluation(pi_pi, P, R, GAMMA)
    for V in (V_vi, V_lin, V_iter):
        assert np.abs(V - V_pi).max() < 1e-6


def test_tables_match_the_environment_samples():
    """The parsed table is what env.step samples: empirical next-state frequencies on slippery FrozenLake."""
    env, t = tables("FrozenLake-v1", True)
    rng = np.random.default_rng(0)
    s, a, n = 5 - 1, 2, 6000  # state 4, action RIGHT
    counts = np.zeros(t["n_states"])
    env.reset(seed=0)
    for _ in range(n):
        env.unwrapped.s = s
        s_next, _, terminated, _, _ = env.step(a)
        if not terminated:
            counts[s_next] += 1
    np.testing.assert_allclose(counts / n, t["P"][s, a], atol=0.03)
    del rng


def test_holes_and_goal_are_absorbing_and_worth_nothing():
    _, t = tables("FrozenLake-v1", False)
    _, V, _ = T.value_iteration(t["P"], t["R"], GAMMA)
    for terminal in (5, 7, 11, 12, 15):  # holes and the goal of the 4x4 map
        assert V[terminal] == 0.0 and t["P"][terminal].sum() == 0.0
    # the shortest path is 6 steps and only the last one is rewarded
    assert V[0] == pytest.approx(GAMMA**5)


def greedy_start_value(Q, t):
    return float(t["initial"] @ T.evaluate_exact(T.greedy_policy(Q), t["P"], t["R"], GAMMA))


@pytest.mark.parametrize("algo", [C.q_learning, C.sarsa])
@pytest.mark.parametrize("env_id,q_init,episodes", [("FrozenLake-v1", 1.0, 100), ("CliffWalking-v1", 0.0, 150)])
def test_sarsa_and_q_learning_reach_the_optimal_greedy_policy(algo, env_id, q_init, episodes):
    """Acceptance: seeded, optimistic initial values and no random actions (epsilon 0)."""
    env, t = tables(env_id, False, max_episode_steps=100)
    _, V_star, _ = T.value_iteration(t["P"], t["R"], GAMMA)
    for seed in (0, 1):
        Q, _ = algo(env, GAMMA, episodes, alpha=0.5, epsilon_start=0.0, epsilon_end=0.0, seed=seed, q_init=q_init)
        assert greedy_start_value(Q, t) == pytest.approx(float(t["initial"] @ V_star), abs=1e-9), seed


def test_q_learning_with_epsilon_greedy_exploration_finds_the_cliff_path_and_sarsa_the_safe_one():
    """Sutton & Barto 2018, example 6.6: under a fixed epsilon, SARSA's on-policy values price in the random
    falls and its greedy path keeps away from the cliff; Q-learning's are those of the greedy policy."""
    env, t = tables("CliffWalking-v1", False, max_episode_steps=100)
    _, V_star, _ = T.value_iteration(t["P"], t["R"], GAMMA)
    kw = dict(alpha=0.5, epsilon_start=0.1, epsilon_end=0.1, seed=0)
    q_value = greedy_start_value(C.q_learning(env, GAMMA, 300, **kw)[0], t)
    sarsa_value = greedy_start_value(C.sarsa(env, GAMMA, 300, **kw)[0], t)
    assert q_value == pytest.approx(float(V_star[36]), abs=1e-9)
    assert sarsa_value < q_value - 1.0


@pytest.mark.parametrize("method", ["mc_first_visit", "mc_every_visit", "td0"])
def test_evaluation_error_falls_with_samples(method):
    """TD(0) and Monte Carlo converge to V^pi of the linear solve: error after 3000 episodes is well below
    the error after 100 (uniform policy on slippery FrozenLake 4x4, no time limit)."""
    env, t = tables("FrozenLake-v1", True, max_episode_steps=0)
    policy = np.full((t["n_states"], t["n_actions"]), 1.0 / t["n_actions"])
    V_exact = T.evaluate_exact(policy, t["P"], t["R"], GAMMA)
    reach = C.reachable_states(t["P"], t["initial"], policy)
    if method == "td0":
        _, history = C.td0_evaluation(env, policy, GAMMA, 3000, seed=0, record_at=(100, 3000))
    else:
        _, history = C.mc_evaluation(env, policy, GAMMA, 3000, first_visit=method == "mc_first_visit", seed=0,
                                     record_at=(100, 3000))
    early, late = (float(np.sqrt(((h["table"] - V_exact)[reach] ** 2).mean())) for h in history)
    assert [h["episodes"] for h in history] == [100, 3000]
    assert late < 0.5 * early and late < 0.05, (early, late)


def test_reachable_states():
    _, t = tables("FrozenLake-v1", False)
    right = np.zeros((16, 4))
    right[:, 2] = 1.0  # always RIGHT from state 0: 0 -> 1 -> 2 -> 3 (and stays)
    np.testing.assert_array_equal(np.flatnonzero(C.reachable_states(t["P"], t["initial"], right)), [0, 1, 2, 3])


def test_one_line_errors():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(UserError, match="cannot make environment 'NoSuchEnv-v0'"):
            C.make_env("NoSuchEnv-v0")
        with pytest.raises(UserError, match="tabular methods need Discrete"):
            C.make_env("CartPole-v1")
        with pytest.raises(UserError, match="tabular methods need Discrete"):
            C.make_env("Blackjack-v1")
        with pytest.raises(UserError, match="does not accept"):
            C.make_env("Taxi-v4", is_slippery=True)

    import gymnasium as gym

    class NoModel(gym.Env):
        observation_space = gym.spaces.Discrete(3)
        action_space = gym.spaces.Discrete(2)

    with pytest.raises(UserError, match="no transition table"):
        C.transition_tables(NoModel())
