"""Dynamic programming on a finite MDP whose model is known: Bellman backups, policy evaluation
(iterative and by a linear solve), policy iteration, value iteration and greedy policies.

Pure numpy (float64), no I/O. The model is two arrays:

``P``       ``[S, A, S]``: ``P[s, a, s']`` = probability that taking ``a`` in ``s`` moves to ``s'``
            AND the episode continues. A transition that terminates contributes its reward but no
            next-state value, so its probability mass is simply missing from ``P`` (rows sum to
            ``1 - Pr(terminated | s, a)``). This is the ``terminated`` convention of ``rl_core``:
            no bootstrap from a terminal state. Absorbing terminal states have all-zero rows.
``R``       ``[S, A]``: expected immediate reward ``E[r | s, a]``.
``policy``  ``[S, A]``: action probabilities pi(a | s) (a deterministic policy is one-hot).
``V``       ``[S]``; ``Q`` ``[S, A]``.

With these, every backup is one line (Bellman 1957; Sutton & Barto 2018, eqs. 4.4 and 4.6)::

    Q(s, a)          = R(s, a) + gamma * sum_s' P(s, a, s') V(s')          (q_from_v)
    (B^pi V)(s)      = sum_a pi(a | s) Q(s, a)                             (expectation backup)
    (B* V)(s)        = max_a Q(s, a)                                       (optimality backup)

Both operators are gamma-contractions in the sup norm, which is why iterating them converges and
why the stopping rule ``||V_{k+1} - V_k|| < tol (1 - gamma) / gamma`` guarantees ``||V_{k+1} -
V_fixed|| < tol`` (Puterman 1994, thm. 6.3.1).
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np

__all__ = [
    "q_from_v",
    "bellman_expectation_backup",
    "bellman_optimality_backup",
    "greedy_policy",
    "optimal_actions",
    "policy_evaluation",
    "evaluate_exact",
    "policy_iteration",
    "value_iteration",
]


def _stop_tol(tol: float, gamma: float) -> float:
    """Sup-norm change between iterates that bounds the distance to the fixed point by ``tol``."""
    return tol * (1.0 - gamma) / gamma if 0.0 < gamma < 1.0 else tol


def q_from_v(V: np.ndarray, P: np.ndarray, R: np.ndarray, gamma: float) -> np.ndarray:
    """One-step lookahead ``Q(s, a) = R(s, a) + gamma * sum_s' P(s, a, s') V(s')``, ``[S, A]``.

    Naive loop: ``for s, a: Q[s, a] = R[s, a] + gamma * sum(P[s, a, t] * V[t] for t in range(S))``.
    """
    return R + gamma * (P @ V)


def bellman_expectation_backup(V: np.ndarray, policy: np.ndarray, P: np.ndarray, R: np.ndarray,
                               gamma: float) -> np.ndarray:
    """``(B^pi V)(s) = sum_a pi(a|s) [R(s, a) + gamma sum_s' P(s, a, s') V(s')]`` (Bellman 1957)."""
    return (policy * q_from_v(V, P, R, gamma)).sum(axis=1)


def bellman_optimality_backup(V: np.ndarray, P: np.ndarray, R: np.ndarray, gamma: float) -> np.ndarray:
    """``(B* V)(s) = max_a [R(s, a) + gamma sum_s' P(s, a, s') V(s')]`` (Bellman 1957)."""
    return q_from_v(V, P, R, gamma).max(axis=1)


def greedy_policy(Q: np.ndarray) -> np.ndarray:
    """The deterministic greedy policy of ``Q`` as a one-hot ``[S, A]`` (ties: the lowest action)."""
    policy = np.zeros_like(Q, dtype=np.float64)
    policy[np.arange(Q.shape[0]), Q.argmax(axis=1)] = 1.0
    return policy


def optimal_actions(Q: np.ndarray, atol: float = 1e-8) -> np.ndarray:
    """Boolean ``[S, A]``: the actions within ``atol`` of ``max_a Q(s, a)`` (the greedy set, ties kept)."""
    return Q >= Q.max(axis=1, keepdims=True) - atol


def policy_evaluation(policy: np.ndarray, P: np.ndarray, R: np.ndarray, gamma: float, tol: float = 1e-10,
                      max_iters: int = 100_000, V0: np.ndarray | None = None
                      ) -> tuple[np.ndarray, dict[str, Any]]:
    """Iterative policy evaluation: ``V_{k+1} = B^pi V_k`` from ``V0`` (zeros) until the sup-norm change
    guarantees ``||V - V^pi|| < tol`` (Bellman 1957; Sutton & Barto 2018, sec. 4.1).

    Returns ``(V, stats)`` with stats ``iterations``, ``delta`` (the last sup-norm change) and
    ``converged``.
    """
    V = np.zeros(P.shape[0]) if V0 is None else np.array(V0, dtype=np.float64)
    stop, delta, k = _stop_tol(tol, gamma), float("inf"), 0
    for k in range(1, max_iters + 1):
        V_new = bellman_expectation_backup(V, policy, P, R, gamma)
        delta = float(np.abs(V_new - V).max())
        V = V_new
        if delta < stop:
            break
    return V, {"iterations": k, "delta": delta, "converged": delta < stop}


def evaluate_exact(policy: np.ndarray, P: np.ndarray, R: np.ndarray, gamma: float) -> np.ndarray:
    """``V^pi`` as the solution of the linear Bellman equation ``(I - gamma P_pi) V = R_pi``, with
    ``P_pi(s, s') = sum_a pi(a|s) P(s, a, s')`` and ``R_pi(s) = sum_a pi(a|s) R(s, a)`` (Howard 1960).

    Needs ``I - gamma P_pi`` non-singular: ``gamma < 1``, or (``gamma = 1``) a policy that
    terminates with probability 1 from every state; otherwise ``ValueError``.
    """
    S = P.shape[0]
    P_pi = np.einsum("sa,sat->st", policy, P)
    R_pi = (policy * R).sum(axis=1)
    try:
        return np.linalg.solve(np.eye(S) - gamma * P_pi, R_pi)
    except np.linalg.LinAlgError:
        raise ValueError("I - gamma P_pi is singular: with gamma = 1 the policy must terminate "
                         "from every state") from None


def policy_iteration(P: np.ndarray, R: np.ndarray, gamma: float,
                     evaluation: Literal["exact", "iterative"] = "exact", tol: float = 1e-10,
                     max_iters: int = 10_000, policy0: np.ndarray | None = None
                     ) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """Policy iteration (Howard 1960): evaluate pi_i, improve to the greedy policy of Q^{pi_i}, stop when
    the policy no longer changes. Returns ``(policy, V, stats)``; stats ``iterations``, ``converged``.

    Improvement keeps the current action wherever it is already greedy to within ``1e-12 * scale``,
    so that ties between equally good actions cannot make the loop cycle.
    """
    S, A = R.shape
    policy = greedy_policy(np.zeros((S, A))) if policy0 is None else np.array(policy0, dtype=np.float64)
    V = np.zeros(S)
    for i in range(1, max_iters + 1):
        if evaluation == "exact":
            V = evaluate_exact(policy, P, R, gamma)
        else:
            V, _ = policy_evaluation(policy, P, R, gamma, tol=tol, V0=V)
        Q = q_from_v(V, P, R, gamma)
        current = policy.argmax(axis=1)
        best = Q.argmax(axis=1)
        eps = 1e-12 * max(1.0, float(np.abs(Q).max()))
        keep = Q[np.arange(S), current] >= Q[np.arange(S), best] - eps
        new = np.where(keep, current, best)
        if np.array_equal(new, current) and np.allclose(policy.max(axis=1), 1.0):
            return policy, V, {"iterations": i, "converged": True}
        policy = np.zeros((S, A))
        policy[np.arange(S), new] = 1.0
    return policy, V, {"iterations": max_iters, "converged": False}


def value_iteration(P: np.ndarray, R: np.ndarray, gamma: float, tol: float = 1e-10, max_iters: int = 1_000_000
                    ) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """Value iteration (Bellman 1957): ``V_{k+1} = B* V_k`` from zeros until ``||V - V*|| < tol``, then
    the greedy policy of ``Q(V)``. Returns ``(policy, V, stats)``; stats ``iterations``, ``delta``,
    ``converged``.
    """
    V = np.zeros(P.shape[0])
    stop, delta, k = _stop_tol(tol, gamma), float("inf"), 0
    for k in range(1, max_iters + 1):
        V_new = bellman_optimality_backup(V, P, R, gamma)
        delta = float(np.abs(V_new - V).max())
        V = V_new
        if delta < stop:
            break
    return greedy_policy(q_from_v(V, P, R, gamma)), V, {"iterations": k, "delta": delta,
                                                         "converged": delta < stop}
