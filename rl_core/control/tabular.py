"""Tabular RL on Gymnasium's toy-text environments (FrozenLake, Taxi, CliffWalking).

Two halves:

* the **model**: :func:`transition_tables` turns ``env.unwrapped.P`` (``P[s][a]`` = a list of
  ``(probability, next_state, reward, terminated)``) into the arrays of :mod:`rl_core.tabular`
  (``P`` ``[S, A, S]`` without the terminating mass, ``R`` ``[S, A]``), so that dynamic programming
  gives the exact answers;
* **learning from samples**, one readable loop each, stepping the real environment: Monte Carlo
  evaluation (first- and every-visit), TD(0) evaluation, SARSA and Q-learning.

Episode ends follow :mod:`rl_core`: a ``terminated`` step's target is its reward alone; a step cut by
a time limit (``truncated``) still bootstraps from its next state, which is real. The one-step
target of a single transition is written out in each loop, ``r + gamma * (1 - terminated) * V(s')``,
the scalar form of :func:`rl_core.offpolicy.td_target`.

Each sample loop returns ``(table, history)``: the final value table and a list of records
``{"episodes", "steps", "table"}`` taken after each episode count in ``record_at`` (copies), from
which the caller measures error against the exact values as the number of samples grows.
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np

from rl_core.infra.config import UserError
from rl_core.offpolicy import linear_schedule

# The toy-text environments with a transition table, as (env_id, is_slippery) pairs (None: the env has
# no such option). FrozenLake's default is slippery; CliffWalking-v1's and Taxi's are not.
TOY_TEXT: tuple[tuple[str, bool | None], ...] = (
    ("FrozenLake-v1", False), ("FrozenLake-v1", True),
    ("FrozenLake8x8-v1", False), ("FrozenLake8x8-v1", True),
    ("Taxi-v4", None), ("CliffWalking-v1", False), ("CliffWalking-v1", True),
)


# ------------------------------------------------------------------------------- the model
def make_env(env_id: str, is_slippery: bool | None = None, max_episode_steps: int | None = None) -> Any:
    """``gym.make`` with one-line errors. ``max_episode_steps``: None keeps the registered time limit,
    0 removes it, N > 0 sets it. A discrete observation and action space is required."""
    import gymnasium as gym
    from gymnasium import spaces

    kwargs: dict[str, Any] = {}
    if is_slippery is not None:
        kwargs["is_slippery"] = is_slippery
    if max_episode_steps is not None:
        kwargs["max_episode_steps"] = -1 if max_episode_steps == 0 else max_episode_steps
    try:
        env = gym.make(env_id, **kwargs)
    except TypeError as e:  # an option the environment does not take, e.g. is_slippery for Taxi
        raise UserError(f"environment {env_id!r} does not accept these options ({e})") from None
    except gym.error.Error as e:
        message = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise UserError(f"cannot make environment {env_id!r}: {message}") from None
    for what, space in (("observation", env.observation_space), ("action", env.action_space)):
        if not isinstance(space, spaces.Discrete) or int(space.start) != 0:
            env.close()
            raise UserError(f"{env_id} has {what} space {space}: tabular methods need Discrete states and "
                            "actions (toy-text environments such as FrozenLake-v1, Taxi-v4, CliffWalking-v1)")
    return env


def transition_tables(env: Any) -> dict[str, Any]:
    """``{"P": [S, A, S], "R": [S, A], "initial": [S], "n_states", "n_actions"}`` from ``env.unwrapped.P``.

    ``P[s, a, s']`` sums the probabilities of the outcomes that reach ``s'`` and do NOT terminate;
    ``R[s, a]`` is the expected reward over all outcomes; ``initial`` the start-state distribution.
    An env without a table is a UserError (dynamic programming needs the model).
    """
    u = env.unwrapped
    table = getattr(u, "P", None)
    if not isinstance(table, dict):
        raise UserError(f"{env.spec.id if env.spec else u} has no transition table (env.unwrapped.P): dynamic "
                        "programming needs the model; toy-text environments such as FrozenLake-v1, Taxi-v4 and "
                        "CliffWalking-v1 have one")
    S, A = int(env.observation_space.n), int(env.action_space.n)
    P, R = np.zeros((S, A, S)), np.zeros((S, A))
    for s in range(S):
        for a in range(A):
            for prob, s_next, reward, terminated in table[s][a]:
                R[s, a] += prob * reward
                if not terminated:
                    P[s, a, int(s_next)] += prob
    initial = np.asarray(getattr(u, "initial_state_distrib", np.eye(S)[0]), dtype=np.float64)
    return {"P": P, "R": R, "initial": initial / initial.sum(), "n_states": S, "n_actions": A}


def reachable_states(P: np.ndarray, initial: np.ndarray, policy: np.ndarray) -> np.ndarray:
    """Boolean ``[S]``: the states that ``policy`` can reach from the start distribution (breadth-first
    over the non-terminating transitions). Sample-based estimates are only defined there."""
    step = (np.einsum("sa,sat->st", policy, P) > 0)
    seen = initial > 0
    frontier = seen.copy()
    while frontier.any():
        new = step[frontier].any(axis=0) & ~seen
        seen |= new
        frontier = new
    return seen


# ------------------------------------------------------------------------------- helpers
def _reset(env: Any, rng: np.random.Generator) -> int:
    obs, _ = env.reset(seed=int(rng.integers(2**31)))
    return int(obs)


def _sampler(policy: np.ndarray, rng: np.random.Generator) -> Callable[[int], int]:
    """``a ~ pi(. | s)`` by inverse CDF (a tenth of the cost of ``rng.choice`` per call)."""
    cdf = policy.cumsum(axis=1)
    last = policy.shape[1] - 1
    return lambda s: min(int(np.searchsorted(cdf[s], rng.random(), side="right")), last)


def epsilon_greedy(q_row: np.ndarray, epsilon: float, rng: np.random.Generator) -> int:
    """With probability epsilon a uniform action, else a greedy one; ties broken uniformly at random
    (with Q initialised to zeros, "the first maximal action" would always be action 0)."""
    if rng.random() < epsilon:
        return int(rng.integers(len(q_row)))
    best = np.flatnonzero(q_row == q_row.max())
    return int(best[rng.integers(len(best))])


def _recorder(record_at: list[int] | tuple[int, ...]) -> tuple[list[dict[str, Any]], Callable[..., None]]:
    history: list[dict[str, Any]] = []
    wanted = set(record_at)

    def record(episodes: int, steps: int, table: np.ndarray) -> None:
        if episodes in wanted:
            history.append({"episodes": episodes, "steps": steps, "table": table.copy()})

    return history, record


def _step_size(alpha: float, alpha_power: float, visits: float) -> float:
    """``alpha / n^power`` for the n-th update of an entry: constant when power = 0; power in (0.5, 1]
    satisfies the Robbins-Monro conditions under which TD(0) and Q-learning converge."""
    return alpha / visits**alpha_power if alpha_power else alpha


# ----------------------------------------------------------------------- policy evaluation
def mc_evaluation(env: Any, policy: np.ndarray, gamma: float, episodes: int, first_visit: bool = True,
                  seed: int = 0, record_at: tuple[int, ...] = ()) -> tuple[np.ndarray, list[dict[str, Any]]]:
    """Monte Carlo evaluation of ``policy`` ``[S, A]``: V(s) is the running mean of the returns that
    followed visits to s (Sutton & Barto 2018, sec. 5.1; first-visit and every-visit, Singh & Sutton
    1996). An episode cut by a time limit contributes its truncated returns: use an env without a
    limit (or one far beyond the discount's horizon) for unbiased estimates."""
    rng = np.random.default_rng(seed)
    S = policy.shape[0]
    V, N = np.zeros(S), np.zeros(S)
    history, record = _recorder(record_at)
    act, steps = _sampler(policy, rng), 0
    for episode in range(1, episodes + 1):
        # 1. play one episode with the policy
        s, trajectory, done = _reset(env, rng), [], False
        while not done:
            a = act(s)
            s_next, r, terminated, truncated, _ = env.step(a)
            trajectory.append((s, float(r)))
            s, done = int(s_next), terminated or truncated
        steps += len(trajectory)
        # 2. returns backwards, G_t = r_t + gamma G_{t+1}; average them into V
        first = {}
        for t, (s_t, _) in enumerate(trajectory):
            first.setdefault(s_t, t)
        G = 0.0
        for t in range(len(trajectory) - 1, -1, -1):
            s_t, r_t = trajectory[t]
            G = r_t + gamma * G
            if not first_visit or first[s_t] == t:
                N[s_t] += 1
                V[s_t] += (G - V[s_t]) / N[s_t]
        record(episode, steps, V)
    return V, history


def td0_evaluation(env: Any, policy: np.ndarray, gamma: float, episodes: int, alpha: float = 0.5,
                   alpha_power: float = 0.7, seed: int = 0, record_at: tuple[int, ...] = ()
                   ) -> tuple[np.ndarray, list[dict[str, Any]]]:
    """TD(0) evaluation of ``policy`` (Sutton 1988): after each step
    ``V(s) += alpha_n (r + gamma (1 - terminated) V(s') - V(s))``, ``alpha_n = alpha / n(s)^alpha_power``."""
    rng = np.random.default_rng(seed)
    S = policy.shape[0]
    V, N = np.zeros(S), np.zeros(S)
    history, record = _recorder(record_at)
    act, steps = _sampler(policy, rng), 0
    for episode in range(1, episodes + 1):
        s, done = _reset(env, rng), False
        while not done:
            a = act(s)
            s_next, r, terminated, truncated, _ = env.step(a)
            s_next = int(s_next)
            target = r + gamma * (0.0 if terminated else V[s_next])  # truncated: bootstrap
            N[s] += 1
            V[s] += _step_size(alpha, alpha_power, N[s]) * (target - V[s])
            s, done, steps = s_next, terminated or truncated, steps + 1
        record(episode, steps, V)
    return V, history


# ------------------------------------------------------------------------------------ control
def _control(env: Any, gamma: float, episodes: int, alpha: float, alpha_power: float, epsilon_start: float,
             epsilon_end: float, epsilon_decay_episodes: int, seed: int, record_at: tuple[int, ...],
             kind: str, q_init: float) -> tuple[np.ndarray, list[dict[str, Any]]]:
    rng = np.random.default_rng(seed)
    S, A = int(env.observation_space.n), int(env.action_space.n)
    Q, N = np.full((S, A), float(q_init)), np.zeros((S, A))
    history, record = _recorder(record_at)
    steps = 0
    for episode in range(1, episodes + 1):
        epsilon = linear_schedule(epsilon_start, epsilon_end, epsilon_decay_episodes, episode - 1)
        s, done = _reset(env, rng), False
        a = epsilon_greedy(Q[s], epsilon, rng)
        while not done:
            s_next, r, terminated, truncated, _ = env.step(a)
            s_next = int(s_next)
            a_next = epsilon_greedy(Q[s_next], epsilon, rng)
            if kind == "sarsa":  # on-policy: the action actually taken next (Rummery & Niranjan 1994)
                bootstrap = Q[s_next, a_next]
            else:  # off-policy: the greedy action (Watkins & Dayan 1992)
                bootstrap = Q[s_next].max()
            target = r + gamma * (0.0 if terminated else bootstrap)  # truncated: bootstrap
            N[s, a] += 1
            Q[s, a] += _step_size(alpha, alpha_power, N[s, a]) * (target - Q[s, a])
            s, a, done, steps = s_next, a_next, terminated or truncated, steps + 1
        record(episode, steps, Q)
    return Q, history


def sarsa(env: Any, gamma: float, episodes: int, alpha: float = 0.5, alpha_power: float = 0.0,
          epsilon_start: float = 1.0, epsilon_end: float = 0.0, epsilon_decay_episodes: int = 1000, seed: int = 0,
          record_at: tuple[int, ...] = (), q_init: float = 0.0) -> tuple[np.ndarray, list[dict[str, Any]]]:
    """SARSA (Rummery & Niranjan 1994): ``Q(s, a) += alpha (r + gamma Q(s', a') - Q(s, a))`` with a' the
    epsilon-greedy action taken next. With epsilon decaying to 0 (GLIE) it converges to Q* (Singh et
    al. 2000); with a fixed epsilon it learns the best epsilon-greedy policy instead (on CliffWalking,
    the safe path away from the cliff). ``q_init`` above every true value (optimistic initial values,
    Sutton & Barto 2018, sec. 2.6) explores without random actions: with epsilon = 0 SARSA's target is
    Q-learning's, and every untried action looks better than it is until tried."""
    return _control(env, gamma, episodes, alpha, alpha_power, epsilon_start, epsilon_end, epsilon_decay_episodes,
                    seed, record_at, "sarsa", q_init)


def q_learning(env: Any, gamma: float, episodes: int, alpha: float = 0.5, alpha_power: float = 0.0,
               epsilon_start: float = 1.0, epsilon_end: float = 0.0, epsilon_decay_episodes: int = 1000,
               seed: int = 0, record_at: tuple[int, ...] = (), q_init: float = 0.0
               ) -> tuple[np.ndarray, list[dict[str, Any]]]:
    """Q-learning (Watkins & Dayan 1992): ``Q(s, a) += alpha (r + gamma max_a' Q(s', a') - Q(s, a))``,
    acting epsilon-greedily; off-policy, so it learns Q* whatever the exploration."""
    return _control(env, gamma, episodes, alpha, alpha_power, epsilon_start, epsilon_end, epsilon_decay_episodes,
                    seed, record_at, "q_learning", q_init)
