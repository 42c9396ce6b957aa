"""rl_core.tabular against naive loops on random MDPs, plus the identities that pin DP down."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rl_core import tabular as T

ROOT = Path(__file__).resolve().parents[2]


def random_mdp(seed: int, S: int = 6, A: int = 3, p_terminate: float = 0.2):
    """A random MDP in the module's convention: each (s, a) terminates with some probability, the rest
    of the mass is spread over next states; one absorbing terminal state (all-zero rows)."""
    rng = np.random.default_rng(seed)
    P = rng.random((S, A, S)) ** 3
    P /= P.sum(axis=2, keepdims=True)
    P *= 1.0 - p_terminate * rng.random((S, A, 1))
    P[-1] = 0.0  # absorbing terminal
    R = rng.normal(size=(S, A))
    R[-1] = 0.0
    policy = rng.random((S, A))
    policy /= policy.sum(axis=1, keepdims=True)
    return P, R, policy


def naive_q(V, P, R, gamma):
    S, A = R.shape
    Q = np.zeros((S, A))
    for s in range(S):
        for a in range(A):
            Q[s, a] = R[s, a] + gamma * sum(P[s, a, t] * V[t] for t in range(S))
    return Q


def naive_expectation(V, policy, P, R, gamma):
    Q = naive_q(V, P, R, gamma)
    return np.array([sum(policy[s, a] * Q[s, a] for a in range(Q.shape[1])) for s in range(Q.shape[0])])


def naive_optimality(V, P, R, gamma):
    Q = naive_q(V, P, R, gamma)
    return np.array([max(Q[s]) for s in range(Q.shape[0])])


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("gamma", [0.0, 0.5, 0.9, 0.99])
def test_backups_match_naive_loops(seed, gamma):
    P, R, policy = random_mdp(seed)
    V = np.random.default_rng(seed + 10).normal(size=P.shape[0])
    np.testing.assert_allclose(T.q_from_v(V, P, R, gamma), naive_q(V, P, R, gamma), atol=1e-12)
    np.testing.assert_allclose(T.bellman_expectation_backup(V, policy, P, R, gamma),
                               naive_expectation(V, policy, P, R, gamma), atol=1e-12)
    np.testing.assert_allclose(T.bellman_optimality_backup(V, P, R, gamma), naive_optimality(V, P, R, gamma),
                               atol=1e-12)


def test_inputs_are_not_modified():
    P, R, policy = random_mdp(3)
    copies = [x.copy() for x in (P, R, policy)]
    V0 = np.ones(P.shape[0])
    T.policy_evaluation(policy, P, R, 0.9, V0=V0)
    T.evaluate_exact(policy, P, R, 0.9)
    T.policy_iteration(P, R, 0.9)
    T.value_iteration(P, R, 0.9)
    for x, c in zip((P, R, policy), copies):
        np.testing.assert_array_equal(x, c)
    np.testing.assert_array_equal(V0, np.ones(P.shape[0]))


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
@pytest.mark.parametrize("gamma", [0.5, 0.9, 0.99])
def test_evaluation_iterative_equals_linear_solve_and_is_the_fixed_point(seed, gamma):
    P, R, policy = random_mdp(seed)
    V_exact = T.evaluate_exact(policy, P, R, gamma)
    V_iter, stats = T.policy_evaluation(policy, P, R, gamma, tol=1e-10)
    assert stats["converged"]
    np.testing.assert_allclose(V_iter, V_exact, atol=1e-9)
    # V^pi is the fixed point of B^pi (the naive backup, to not test the module with itself)
    np.testing.assert_allclose(naive_expectation(V_exact, policy, P, R, gamma), V_exact, atol=1e-10)
    assert V_exact[-1] == 0.0  # the absorbing terminal state is worth nothing


def test_evaluation_by_monte_carlo_enumeration_of_a_chain():
    """A 3-state deterministic chain 0 -> 1 -> 2 -> end, rewards 1, 2, 3: V(0) = 1 + g 2 + g^2 3."""
    g = 0.9
    P = np.zeros((3, 1, 3))
    P[0, 0, 1] = P[1, 0, 2] = 1.0  # the step out of state 2 terminates: no mass
    R = np.array([[1.0], [2.0], [3.0]])
    V = T.evaluate_exact(np.ones((3, 1)), P, R, g)
    np.testing.assert_allclose(V, [1 + g * 2 + g * g * 3, 2 + g * 3, 3.0])
    # with gamma = 1 the terminating chain still has a unique value
    np.testing.assert_allclose(T.evaluate_exact(np.ones((3, 1)), P, R, 1.0), [6.0, 5.0, 3.0])


def test_gamma_one_without_termination_is_an_error():
    P = np.zeros((2, 1, 2))
    P[0, 0, 1] = P[1, 0, 0] = 1.0  # a loop that never ends
    with pytest.raises(ValueError, match="singular"):
        T.evaluate_exact(np.ones((2, 1)), P, np.ones((2, 1)), 1.0)


def brute_force_optimal_values(P, R, gamma):
    """max over all deterministic policies of their exact values (A^S of them: tiny MDPs only)."""
    import itertools

    S, A = R.shape
    best = np.full(S, -np.inf)
    for actions in itertools.product(range(A), repeat=S):
        policy = np.zeros((S, A))
        policy[np.arange(S), actions] = 1.0
        best = np.maximum(best, T.evaluate_exact(policy, P, R, gamma))
    return best


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4])
@pytest.mark.parametrize("gamma", [0.5, 0.95])
def test_policy_iteration_value_iteration_and_brute_force_agree(seed, gamma):
    P, R, _ = random_mdp(seed, S=5, A=3)
    V_star = brute_force_optimal_values(P, R, gamma)
    pi_pi, V_pi, s_pi = T.policy_iteration(P, R, gamma)
    pi_vi, V_vi, s_vi = T.value_iteration(P, R, gamma, tol=1e-10)
    pi_it, V_it, _ = T.policy_iteration(P, R, gamma, evaluation="iterative")
    assert s_pi["converged"] and s_vi["converged"]
    for V in (V_pi, V_vi, V_it, T.evaluate_exact(pi_vi, P, R, gamma), T.evaluate_exact(pi_it, P, R, gamma)):
        np.testing.assert_allclose(V, V_star, atol=1e-8)
    # V* satisfies the optimality equation
    np.testing.assert_allclose(naive_optimality(V_star, P, R, gamma), V_star, atol=1e-10)


def test_greedy_policy_and_optimal_actions():
    Q = np.array([[1.0, 3.0, 3.0], [0.0, -1.0, -2.0]])
    np.testing.assert_array_equal(T.greedy_policy(Q), [[0, 1, 0], [1, 0, 0]])
    np.testing.assert_array_equal(T.optimal_actions(Q), [[False, True, True], [True, False, False]])


def test_policy_iteration_does_not_cycle_on_ties():
    """Two actions with identical outcomes everywhere: the first evaluation is already optimal."""
    P = np.zeros((2, 2, 2))
    P[0, :, 1] = 1.0
    R = np.ones((2, 2))
    policy, V, stats = T.policy_iteration(P, R, 0.9)
    assert stats["converged"] and stats["iterations"] == 1
    np.testing.assert_allclose(V, [1.9, 1.0])


def test_value_iteration_stopping_rule_bounds_the_error():
    P, R, _ = random_mdp(7)
    V_star = T.policy_iteration(P, R, 0.9)[1]
    for tol in (1e-2, 1e-4, 1e-6):
        _, V, _ = T.value_iteration(P, R, 0.9, tol=tol)
        assert np.abs(V - V_star).max() < tol


def test_tabular_imports_numpy_only():
    code = "import rl_core.tabular, sys; print(' '.join(sorted(sys.modules)))"
    mods = set(subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                              check=True).stdout.split())
    for heavy in ("torch", "gymnasium", "transformers", "rlhf"):
        assert heavy not in mods, heavy
