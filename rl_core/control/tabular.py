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

import sys
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from rl_core.control.tabular_config import CONTROL_METHODS, EVALUATION_METHODS, TabularConfig
from rl_core.infra.config import UserError
from rl_core.infra.runs import SUMMARY_FILE, write_json
from rl_core.offpolicy import linear_schedule
from rl_core.tabular import (
    evaluate_exact,
    greedy_policy,
    optimal_actions,
    policy_evaluation,
    policy_iteration,
    q_from_v,
    value_iteration,
)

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
    except TypeError:  # an option the environment does not take, e.g. is_slippery for Taxi
        raise UserError(f"environment {env_id!r} does not accept is_slippery (set is_slippery: null)") from None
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


def td0_evaluation(env: Any, policy: np.ndarray, gamma: float, episodes: int, alpha: float = 1.0,
                   alpha_power: float = 0.6, seed: int = 0, record_at: tuple[int, ...] = ()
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


# ---------------------------------------------------------------------------- `rlhf tabular`
TABLES_FILE = "tables.npz"
ERROR_PLOT = "error_vs_samples.png"


def _errors(V: np.ndarray, V_exact: np.ndarray, reach: np.ndarray) -> dict[str, float]:
    """RMS and max error over the states the evaluated policy reaches (the others are never sampled)."""
    d = (V - V_exact)[reach]
    return {"rmse": float(np.sqrt((d**2).mean())), "max_abs_error": float(np.abs(d).max())}


def run_tabular(cfg: TabularConfig, resume: bool = False) -> dict[str, Any]:
    """Dynamic programming, sample-based evaluation and control on one toy-text environment; write
    summary.json, tables.npz (every value table and policy) and error_vs_samples.png.

    A run takes seconds and holds no state worth resuming: ``resume`` simply runs it again.
    """
    del resume
    out = Path(cfg.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    methods = set(cfg.methods)
    arrays: dict[str, np.ndarray] = {}
    summary: dict[str, Any] = {"env_id": cfg.env_id, "is_slippery": cfg.is_slippery, "gamma": cfg.gamma,
                               "seed": cfg.seed}

    # ---- 1. the model, from the environment's transition table
    env = make_env(cfg.env_id, cfg.is_slippery, cfg.max_episode_steps)
    t = transition_tables(env)
    P, R, initial = t["P"], t["R"], t["initial"]
    summary.update(n_states=t["n_states"], n_actions=t["n_actions"])

    # ---- 2. dynamic programming: policy iteration (the reference), value iteration, the linear solve
    t0 = time.perf_counter()
    pi_star, V_star, pi_stats = policy_iteration(P, R, cfg.gamma, tol=cfg.dp_tol)
    dp: dict[str, Any] = {"policy_iteration": {**pi_stats, "start_value": float(initial @ V_star)}}
    arrays.update(V_star=V_star, Q_star=q_from_v(V_star, P, R, cfg.gamma), policy_star=pi_star)
    if "value_iteration" in methods:
        pi_vi, V_vi, vi_stats = value_iteration(P, R, cfg.gamma, tol=cfg.dp_tol)
        V_lin = evaluate_exact(pi_vi, P, R, cfg.gamma)
        dp["value_iteration"] = {**vi_stats, "max_abs_diff_vs_policy_iteration": float(np.abs(V_vi - V_star).max()),
                                 "linear_solve_of_its_policy_max_abs_diff": float(np.abs(V_lin - V_star).max())}
        arrays["V_value_iteration"] = V_vi
    if "policy_evaluation" in methods:
        V_it, pe_stats = policy_evaluation(pi_star, P, R, cfg.gamma, tol=cfg.dp_tol)
        dp["policy_evaluation"] = {**pe_stats, "max_abs_diff_vs_linear_solve": float(np.abs(V_it - V_star).max())}
    dp["seconds"] = time.perf_counter() - t0
    summary["dp"] = dp

    # ---- 3. sample-based evaluation of a fixed policy against its exact values
    policy = pi_star if cfg.eval_policy == "optimal" else np.full_like(R, 1.0 / t["n_actions"])
    V_exact = evaluate_exact(policy, P, R, cfg.gamma)
    reach = reachable_states(P, initial, policy)
    arrays.update(V_eval_exact=V_exact, eval_policy=policy)
    record_at = tuple(sorted({n for n in cfg.record_at if n <= cfg.eval_episodes} | {cfg.eval_episodes}))
    evaluation: dict[str, Any] = {}
    eval_env = make_env(cfg.env_id, cfg.is_slippery, cfg.eval_max_episode_steps)
    for name in EVALUATION_METHODS:
        if name not in methods:
            continue
        t0 = time.perf_counter()
        if name == "td0":
            V, history = td0_evaluation(eval_env, policy, cfg.gamma, cfg.eval_episodes, cfg.td_alpha,
                                        cfg.td_alpha_power, cfg.seed, record_at)
        else:
            V, history = mc_evaluation(eval_env, policy, cfg.gamma, cfg.eval_episodes, name == "mc_first_visit",
                                       cfg.seed, record_at)
        evaluation[name] = {"seconds": time.perf_counter() - t0, "curve": [
            {"episodes": h["episodes"], "steps": h["steps"], **_errors(h["table"], V_exact, reach)} for h in history]}
        arrays[f"V_{name}"] = V
    if evaluation:
        summary["evaluation"] = {"policy": cfg.eval_policy, "reachable_states": int(reach.sum()),
                                 "exact_start_value": float(initial @ V_exact), **evaluation}

    # ---- 4. control from samples: is the learned greedy policy optimal?
    control: dict[str, Any] = {}
    optimal_start = float(initial @ V_star)
    steps_at = tuple(sorted({n for n in cfg.record_at if n <= cfg.control_episodes} | {cfg.control_episodes}))
    for name in CONTROL_METHODS:
        if name not in methods:
            continue
        t0 = time.perf_counter()
        algo = sarsa if name == "sarsa" else q_learning
        Q, history = algo(env, cfg.gamma, cfg.control_episodes, cfg.alpha, cfg.alpha_power, cfg.epsilon_start,
                          cfg.epsilon_end, cfg.epsilon_decay_episodes, cfg.seed, steps_at, cfg.q_init)
        curve = []
        for h in history:
            greedy = greedy_policy(h["table"])
            curve.append({"episodes": h["episodes"], "steps": h["steps"],
                          "greedy_start_value": float(initial @ evaluate_exact(greedy, P, R, cfg.gamma))})
        greedy = greedy_policy(Q)
        on_path = reachable_states(P, initial, greedy)
        best = optimal_actions(arrays["Q_star"], atol=1e-8)
        control[name] = {
            "seconds": time.perf_counter() - t0, "greedy_start_value": curve[-1]["greedy_start_value"],
            "optimal_start_value": optimal_start,
            "optimal": bool(abs(curve[-1]["greedy_start_value"] - optimal_start) < 1e-6),
            # where the greedy policy goes, does it take an optimal action?
            "optimal_actions_on_its_path": float(best[on_path, greedy[on_path].argmax(axis=1)].mean()),
            "curve": curve}
        arrays[f"Q_{name}"] = Q
    if control:
        summary["control"] = control
    env.close()
    eval_env.close()

    # ---- 5. outputs
    np.savez(out / TABLES_FILE, **arrays)
    write_json(out / SUMMARY_FILE, summary)
    if cfg.plot and (evaluation or control):
        plot_tabular(out, cfg, summary)
    print(format_summary(cfg, summary), file=sys.stderr, flush=True)
    return summary


def format_summary(cfg: TabularConfig, summary: dict[str, Any]) -> str:
    """The run's figures as Markdown tables (printed at the end; the docs quote them)."""
    lines = [f"## {cfg.env_label}, gamma {cfg.gamma}", ""]
    dp = summary["dp"]
    lines.append(f"policy iteration: {dp['policy_iteration']['iterations']} iterations, "
                 f"V*(start) = {dp['policy_iteration']['start_value']:.6f}")
    if "value_iteration" in dp:
        vi = dp["value_iteration"]
        lines.append(f"value iteration: {vi['iterations']} sweeps, max |V_VI - V_PI| = "
                     f"{vi['max_abs_diff_vs_policy_iteration']:.2e}, linear solve of its policy vs V_PI: "
                     f"{vi['linear_solve_of_its_policy_max_abs_diff']:.2e}")
    if "policy_evaluation" in dp:
        pe = dp["policy_evaluation"]
        lines.append(f"iterative policy evaluation: {pe['iterations']} sweeps, max |V_iter - V_linear| = "
                     f"{pe['max_abs_diff_vs_linear_solve']:.2e}")
    ev = summary.get("evaluation")
    if ev:
        names = [m for m in EVALUATION_METHODS if m in ev]
        lines += ["", f"evaluation of the {ev['policy']} policy (V(start) = {ev['exact_start_value']:.4f}); RMS error "
                  f"over its {ev['reachable_states']} reachable states:", "",
                  "| episodes | steps | " + " | ".join(names) + " |", "|---:|---:|" + "---:|" * len(names)]
        for i, row in enumerate(ev[names[0]]["curve"]):
            lines.append(f"| {row['episodes']} | {row['steps']} | "
                         + " | ".join(f"{ev[n]['curve'][i]['rmse']:.4f}" for n in names) + " |")
    for name, c in summary.get("control", {}).items():
        lines.append(f"{name}: greedy policy's V(start) = {c['greedy_start_value']:.6f} vs V* = "
                     f"{c['optimal_start_value']:.6f} -> {'optimal' if c['optimal'] else 'NOT optimal'} "
                     f"({c['seconds']:.1f}s)")
    return "\n".join(lines)


def plot_tabular(out: Path, cfg: TabularConfig, summary: dict[str, Any]) -> Path | None:
    """error_vs_samples.png: MC/TD(0) RMS error vs episodes (log-log) and the control methods' greedy value."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib not installed: no plot", file=sys.stderr)
        return None
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), dpi=100)
    ev = summary.get("evaluation", {})
    for name in EVALUATION_METHODS:
        if name in ev:
            curve = ev[name]["curve"]
            axes[0].loglog([r["episodes"] for r in curve], [max(r["rmse"], 1e-12) for r in curve], "o-", ms=3,
                           label=name)
    axes[0].set_xlabel("episodes")
    axes[0].set_ylabel("RMS error vs exact V (reachable states)")
    axes[0].set_title(f"evaluation of the {cfg.eval_policy} policy")
    for name, c in summary.get("control", {}).items():
        axes[1].semilogx([r["episodes"] for r in c["curve"]], [r["greedy_start_value"] for r in c["curve"]], "o-",
                         ms=3, label=name)
    if "control" in summary:
        axes[1].axhline(summary["dp"]["policy_iteration"]["start_value"], color="gray", ls="--", lw=1, label="V*")
    axes[1].set_xlabel("episodes")
    axes[1].set_ylabel("exact V(start) of the greedy policy")
    axes[1].set_title("control")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"{cfg.env_label}, gamma {cfg.gamma}")
    fig.tight_layout()
    path = out / ERROR_PLOT
    fig.savefig(path)
    plt.close(fig)
    return path
