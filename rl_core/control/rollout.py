"""Vector-environment rollouts for Gymnasium 1.x, with the episode boundaries done right.

A Gymnasium 1.x vector env resets a finished sub-env by itself ("autoreset"), in one of two ways,
announced in ``envs.metadata["autoreset_mode"]``:

* ``NEXT_STEP`` (the default, and the only mode of native batched envs such as CartPole's): the
  step that ends an episode returns the episode's true final observation; the NEXT call to
  ``step`` ignores that sub-env's action and returns the reset observation with reward 0 and no
  termination. That call is not a transition of any episode: we record it with ``mask = 0`` (it is
  dropped from the update and not counted as an env step), and ``next_values`` of the ending step
  is V of the final observation, which is exactly the value computed for the following slot.
* ``SAME_STEP`` (what :func:`make_vec_env` asks of ``SyncVectorEnv``): the ending step already
  returns the reset observation; the true final one is ``infos["final_obs"][i]`` (present where
  ``infos["_final_obs"][i]``). Every slot is a real transition; ``next_values`` of an ending step is
  V of ``final_obs``, computed separately.

Either way the rollout hands the trainer ``[N, T]`` tensors (N envs, time last) with
``terminated`` (no bootstrap), ``truncated`` (bootstrap from V(true final obs)), ``done`` (cut the
trace), ``mask`` and ``next_values``, which is what :func:`rl_core.advantages.gae` takes; nothing
crosses an episode boundary.

Box actions: the policy's sample is stored and scored UNCLIPPED; only the copy sent to ``step`` is
clipped to the env's bounds (clipping the stored action would make log pi(a|s) wrong).
"""

from __future__ import annotations

import functools
import importlib
import os
import pickle
import sys
from typing import Any, Callable

import numpy as np
import torch

from rl_core.infra.config import UserError


# ------------------------------------------------------------------------------------- envs
def make_vec_env(env_id: str, num_envs: int, vectorization: str = "sync") -> Any:
    """Build a vector env; unknown ids and impossible vectorisations are one-line UserErrors.

    ``sync`` builds the ``SyncVectorEnv`` from ``functools.partial(gym.make, env_id)`` (not
    ``gym.make_vec``'s local closure) so that the env pickles into a checkpoint, in SAME_STEP
    autoreset mode. ``vector_entry_point`` is the env's native batched implementation (NEXT_STEP).
    """
    import gymnasium as gym

    env_id = import_env_module(env_id)
    try:
        if vectorization == "vector_entry_point":
            return gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="vector_entry_point")
        gym.spec(env_id)  # fail fast, before building num_envs copies
        return gym.vector.SyncVectorEnv([functools.partial(gym.make, env_id) for _ in range(num_envs)],
                                        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    except gym.error.Error as e:
        message = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise UserError(f"cannot make environment {env_id!r}: {message}") from None


def import_env_module(env_id: str) -> str:
    """Gymnasium's ``module:EnvId`` syntax (as in ``gymnasium.make``): import ``module`` (which registers
    the env) and return ``EnvId``. The current directory is searched too, as ``python -m`` would, since
    the ``rlhf`` console script does not put it on ``sys.path``."""
    if ":" not in env_id:
        return env_id
    module, _, name = env_id.partition(":")
    try:
        importlib.import_module(module)
    except ModuleNotFoundError as e:
        if e.name != module.split(".")[0] or os.getcwd() in sys.path:
            raise UserError(f"cannot make environment {env_id!r}: importing {module!r} failed ({e})") from None
        sys.path.append(os.getcwd())
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as e2:
            raise UserError(f"cannot make environment {env_id!r}: no module {module!r} ({e2})") from None
    except Exception as e:  # noqa: BLE001 - the user's module failed while importing: one line, its error
        raise UserError(f"cannot make environment {env_id!r}: importing {module!r} raised "
                        f"{type(e).__name__}: {e}") from None
    return name


def autoreset_mode(envs: Any) -> str:
    """``"next_step"`` or ``"same_step"``; a disabled or unknown mode is a UserError."""
    from gymnasium.vector import AutoresetMode

    mode = envs.metadata.get("autoreset_mode", AutoresetMode.NEXT_STEP)
    if mode in (AutoresetMode.NEXT_STEP, "NextStep"):
        return "next_step"
    if mode in (AutoresetMode.SAME_STEP, "SameStep"):
        return "same_step"
    raise UserError(f"unsupported autoreset mode {mode!r}: rlhf control needs NEXT_STEP or SAME_STEP")


def _tensor(x: np.ndarray) -> torch.Tensor:
    """A C-contiguous copy in torch memory. The same observation must reach the network with the
    same memory layout every time: native vector envs return Fortran-ordered arrays (CartPole's
    ``state.T``) while a checkpointed copy is C-ordered, and BLAS rounds a transposed input
    differently in the last bit -- enough to make a resumed run differ from an uninterrupted one."""
    return torch.tensor(np.ascontiguousarray(x))


# ---------------------------------------------------------------------------- normalisation
class RunningMeanStd:
    """Running mean / variance over a stream of batches (Chan et al. parallel update, as SB3)."""

    def __init__(self, shape: tuple[int, ...] = ()):
        self.mean = np.zeros(shape, np.float64)
        self.var = np.ones(shape, np.float64)
        self.count = 1e-4

    def update(self, x: np.ndarray) -> None:
        if x.shape[0] == 0:
            return
        batch_mean, batch_var, n = x.mean(axis=0), x.var(axis=0), x.shape[0]
        delta = batch_mean - self.mean
        total = self.count + n
        m2 = self.var * self.count + batch_var * n + delta**2 * self.count * n / total
        self.mean = self.mean + delta * n / total
        self.var = m2 / total
        self.count = total

    def state_dict(self) -> dict[str, Any]:
        return {"mean": self.mean.copy(), "var": self.var.copy(), "count": self.count}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.mean, self.var, self.count = np.array(state["mean"]), np.array(state["var"]), float(state["count"])


class Normalizer:
    """Optional observation normalisation and reward scaling (SB3 ``VecNormalize`` semantics).

    Observations: ``clip((obs - mean) / sqrt(var + eps), +-clip_obs)`` with running statistics of
    every observation the training envs returned. Rewards: divided by the running std of the
    discounted return ``R <- gamma * R + r`` (reset at episode ends), not centred, then clipped.
    With both off this is the identity. Its state goes into the checkpoint.
    """

    def __init__(self, obs_dim: int, num_envs: int, *, norm_obs: bool, norm_reward: bool, gamma: float,
                 clip_obs: float = 10.0, clip_reward: float = 10.0, eps: float = 1e-8):
        self.norm_obs, self.norm_reward = norm_obs, norm_reward
        self.gamma, self.clip_obs, self.clip_reward, self.eps = gamma, clip_obs, clip_reward, eps
        self.obs_rms = RunningMeanStd((obs_dim,))
        self.ret_rms = RunningMeanStd(())
        self.discounted_return = np.zeros(num_envs, np.float64)

    def obs(self, obs: np.ndarray) -> np.ndarray:
        if not self.norm_obs:
            return np.asarray(obs, dtype=np.float32)
        z = (obs - self.obs_rms.mean) / np.sqrt(self.obs_rms.var + self.eps)
        return np.clip(z, -self.clip_obs, self.clip_obs).astype(np.float32)

    def update_obs(self, obs: np.ndarray) -> None:
        if self.norm_obs:
            self.obs_rms.update(np.asarray(obs, dtype=np.float64))

    def reward(self, rewards: np.ndarray, done: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """Scaled training rewards; updates the return statistics from the real (``mask``) slots."""
        if not self.norm_reward:
            return np.asarray(rewards, dtype=np.float32)
        self.discounted_return = self.discounted_return * self.gamma + rewards
        self.ret_rms.update(self.discounted_return[mask])
        scaled = np.clip(rewards / np.sqrt(self.ret_rms.var + self.eps), -self.clip_reward, self.clip_reward)
        self.discounted_return[done] = 0.0
        return scaled.astype(np.float32)

    def state_dict(self) -> dict[str, Any]:
        return {"obs_rms": self.obs_rms.state_dict(), "ret_rms": self.ret_rms.state_dict(),
                "discounted_return": self.discounted_return.copy()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.obs_rms.load_state_dict(state["obs_rms"])
        self.ret_rms.load_state_dict(state["ret_rms"])
        self.discounted_return = np.array(state["discounted_return"])


# ---------------------------------------------------------------------------------- rollouts
class RolloutCollector:
    """Steps a training vector env with the current policy and returns ``[N, T]`` rollouts.

    It owns the env and the running per-env state across rollouts (current observation, which
    sub-envs will autoreset on the next step, running episode returns), so consecutive rollouts
    continue the same episodes. ``state_dict`` pickles all of it (env included) for exact resume.
    """

    def __init__(self, envs: Any, spec: dict[str, Any], normalizer: Normalizer, seed: int):
        self.envs, self.spec, self.normalizer = envs, spec, normalizer
        self.mode = autoreset_mode(envs)
        self.num_envs = envs.num_envs
        obs, _ = envs.reset(seed=seed)
        self.obs = np.ascontiguousarray(obs)
        normalizer.update_obs(self.obs)
        self.autoreset = np.zeros(self.num_envs, bool)  # NEXT_STEP: the next step of env i is a reset
        self.episode_return = np.zeros(self.num_envs, np.float64)
        self.episode_length = np.zeros(self.num_envs, np.int64)
        self.nonfinite_steps = 0  # vector steps whose observations or rewards held a NaN/inf (the env's fault)

    def _check_finite(self, obs: np.ndarray, rewards: np.ndarray) -> None:
        if not (np.isfinite(rewards).all() and np.isfinite(obs).all()):
            self.nonfinite_steps += 1

    def _env_actions(self, a: np.ndarray) -> np.ndarray:
        if self.spec["kind"] == "box":
            return np.clip(a, self.spec["low"], self.spec["high"])
        return a

    def collect(self, agent: Any, n_steps: int, generator: torch.Generator | None = None) -> dict[str, Any]:
        """Run ``n_steps`` vector steps. Returns tensors ``[N, T]`` (obs ``[N, T, obs_dim]``; Box
        actions ``[N, T, act_dim]``): ``obs`` (normalised, as the agent saw them), ``actions``
        (unclipped), ``logprobs``, ``values``, ``next_values`` (V(true s_{t+1})), ``rewards``
        (training rewards, scaled if norm_reward), ``terminated``, ``truncated``, ``done``, ``mask``
        (1 on real transitions); plus ``episode_returns`` / ``episode_lengths`` (raw rewards) of
        the episodes that ended, and ``env_steps`` (real transitions).

        ``agent`` is an :class:`~rl_core.control.agents.ActorCritic` or anything with its ``rollout_sampler``
        (the per-step actions), ``evaluate`` (the log-probs and values of all slots, in one batch afterwards)
        and ``value``. Without a critic (``agent.value`` returns None) values and next_values are zeros.
        """
        N, T = self.num_envs, n_steps
        # per-step results go into preallocated [T, N] numpy arrays (one tensor each at the end): the
        # per-step cost of a 64-unit policy is mostly Python/numpy/torch dispatch, not arithmetic
        obs_np = np.empty((T, N, self.obs.shape[-1]), np.float32)  # normalised, C-ordered (see _tensor)
        act_np = (np.empty((T, N), np.int64) if self.spec["kind"] == "discrete"
                  else np.empty((T, N, self.spec["dim"]), np.float32))
        rew_np = np.empty((T, N), np.float32)
        term_np, trunc_np, mask_np = (np.empty((T, N), bool) for _ in range(3))
        final_values = {}
        episode_returns: list[float] = []
        episode_lengths: list[int] = []
        all_real = np.ones(N, bool)
        next_step = self.mode == "next_step"
        # the weights are fixed during the rollout: actions come from a numpy copy of the actor, and the
        # log-probs and values of all T x N slots from one batched torch pass after the loop
        sample = agent.rollout_sampler(generator, T, N)
        for t in range(T):
            obs_np[t] = self.normalizer.obs(self.obs)
            act_np[t] = sample(t, obs_np[t])
            next_obs, rewards, terminated, truncated, infos = self.envs.step(self._env_actions(act_np[t]))
            terminated, truncated = np.asarray(terminated, bool), np.asarray(truncated, bool)
            self._check_finite(next_obs, rewards)
            # NEXT_STEP: a sub-env that ended last step was only reset now -- not a transition.
            mask = ~self.autoreset if next_step else all_real
            rewards = np.where(mask, np.asarray(rewards, np.float64), 0.0)
            done = (terminated | truncated) & mask
            any_done = done.any()

            if any_done and not next_step:
                # The true s_{t+1} of an ending episode; the obs returned is already the reset one.
                idx = np.flatnonzero(done)
                final = np.stack([infos["final_obs"][i] for i in idx])
                with torch.inference_mode():
                    v = agent.value(_tensor(self.normalizer.obs(final)))
                if v is not None:
                    final_values[t] = (idx, v)

            self.episode_return += rewards
            self.episode_length += mask
            if any_done:
                for i in np.flatnonzero(done):
                    episode_returns.append(float(self.episode_return[i]))
                    episode_lengths.append(int(self.episode_length[i]))
                self.episode_return[done] = 0.0
                self.episode_length[done] = 0

            rew_np[t] = self.normalizer.reward(rewards, done, mask)
            np.logical_and(terminated, mask, out=term_np[t])
            np.logical_and(truncated, mask, out=trunc_np[t])
            mask_np[t] = mask

            self.obs = np.ascontiguousarray(next_obs)
            self.normalizer.update_obs(self.obs)
            self.autoreset = done if next_step else np.zeros(N, bool)

        obs_all = torch.from_numpy(obs_np).transpose(0, 1).contiguous()  # [N, T, obs_dim]
        actions = torch.from_numpy(act_np).transpose(0, 1).contiguous()  # [N, T] or [N, T, act_dim]
        with torch.inference_mode():
            last = agent.value(_tensor(self.normalizer.obs(self.obs)))
            logprobs, _, values = agent.evaluate(obs_all.flatten(0, 1), actions.flatten(0, 1))
        # [N, T]; clone leaves inference mode
        logprobs = logprobs.reshape(N, T).clone()
        values = torch.zeros(N, T) if values is None else values.reshape(N, T).clone()
        last = torch.zeros(N) if last is None else last.clone()
        # next_values[:, t] = V(obs of slot t+1): in NEXT_STEP that is the true final obs after an
        # ending step (the following slot is the masked reset step); in SAME_STEP it is replaced
        # below by V(final_obs). The last slot bootstraps from the current observation.
        next_values = torch.cat([values[:, 1:], last.unsqueeze(1)], dim=1)
        for t, (idx, v) in final_values.items():
            next_values[torch.from_numpy(idx), t] = v.clone()

        def nt(a: np.ndarray) -> torch.Tensor:  # [T, N] numpy -> [N, T] tensor
            return torch.from_numpy(np.ascontiguousarray(a.T))

        terminated, truncated, mask = nt(term_np), nt(trunc_np), nt(mask_np)
        return {
            "obs": obs_all,
            "actions": actions,
            "logprobs": logprobs,
            "values": values,
            "next_values": next_values,
            "rewards": nt(rew_np),
            "terminated": terminated,
            "truncated": truncated,
            "done": terminated | truncated,
            "mask": mask,
            "episode_returns": episode_returns,
            "episode_lengths": episode_lengths,
            "env_steps": int(mask.sum()),
        }

    def step(self, env_actions: np.ndarray) -> dict[str, Any]:
        """One vector step for an off-policy learner: the transitions it produced, for a replay buffer.

        Returns ``obs`` (raw s), ``next_obs`` (the TRUE s', final observation at an episode end),
        ``rewards``, ``terminated`` -- all restricted to the real transitions (``valid``: a NEXT_STEP
        reset slot is none) -- ``valid`` ``[N]``, and ``episode_returns``/``episode_lengths`` of the
        episodes that ended. Observations are not normalised here (off-policy learners take raw ones).
        """
        obs = self.obs
        next_obs, rewards, terminated, truncated, infos = self.envs.step(env_actions)
        terminated, truncated = np.asarray(terminated, bool), np.asarray(truncated, bool)
        self._check_finite(next_obs, rewards)
        valid = ~self.autoreset if self.mode == "next_step" else np.ones(self.num_envs, bool)
        rewards = np.where(valid, np.asarray(rewards, np.float64), 0.0)
        done = (terminated | truncated) & valid
        true_next = np.array(next_obs, dtype=np.float32, copy=True)
        if self.mode == "same_step":
            for i in np.flatnonzero(done):
                true_next[i] = infos["final_obs"][i]
        self.episode_return += rewards
        self.episode_length += valid
        ended = np.flatnonzero(done)
        episode_returns = [float(self.episode_return[i]) for i in ended]
        episode_lengths = [int(self.episode_length[i]) for i in ended]
        self.episode_return[done] = 0.0
        self.episode_length[done] = 0
        self.obs = np.ascontiguousarray(next_obs)
        self.autoreset = done if self.mode == "next_step" else np.zeros(self.num_envs, bool)
        return {"obs": obs[valid], "next_obs": true_next[valid], "rewards": rewards[valid],
                "terminated": terminated[valid], "valid": valid, "env_steps": int(valid.sum()),
                "episode_returns": episode_returns, "episode_lengths": episode_lengths}

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue bit-for-bit: the pickled env (its sub-envs' states and RNGs)
        and the collector's per-env bookkeeping. Envs that cannot be pickled raise UserError."""
        try:
            env_bytes = pickle.dumps(self.envs)
        except Exception as e:  # noqa: BLE001 - any env-specific pickling failure
            raise UserError(f"cannot checkpoint environment {self.envs}: {e}") from None
        return {"envs": env_bytes, "obs": self.obs.copy(), "autoreset": self.autoreset.copy(),
                "episode_return": self.episode_return.copy(), "episode_length": self.episode_length.copy(),
                "nonfinite_steps": self.nonfinite_steps}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.envs.close()
        self.envs = pickle.loads(state["envs"])
        self.obs, self.autoreset = np.array(state["obs"]), np.array(state["autoreset"])
        self.episode_return = np.array(state["episode_return"])
        self.episode_length = np.array(state["episode_length"])
        self.nonfinite_steps = int(state.get("nonfinite_steps", 0))


# -------------------------------------------------------------------------------- evaluation
def policy_fn(agent: Any, normalizer: Normalizer) -> Callable[[np.ndarray], np.ndarray]:
    """The deterministic policy (argmax / Gaussian mean), clipped to the action bounds by the
    evaluator, as a numpy function of raw observations (normalised with frozen statistics)."""

    def act(obs: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            actions, _, _ = agent.act(_tensor(normalizer.obs(obs)), deterministic=True)
        return actions.numpy()

    return act


def evaluate_episodes(policy: Callable[[np.ndarray], np.ndarray], envs: Any, seed: int,
                      max_steps: int = 1_000_000) -> tuple[list[float], list[int]]:
    """Run exactly one episode in each sub-env of ``envs`` (so ``num_envs`` episodes), all reset with
    ``seed, seed + 1, ...``; return their undiscounted returns and lengths.

    ``policy`` maps a batch of raw observations to actions; Box actions are clipped to the bounds.
    Sub-envs that finished keep stepping (the vector env steps all of them) but no longer count.
    """
    from gymnasium import spaces

    space = envs.single_action_space
    low_high = (space.low, space.high) if isinstance(space, spaces.Box) else None
    n = envs.num_envs
    obs, _ = envs.reset(seed=seed)
    returns, lengths = np.zeros(n), np.zeros(n, np.int64)
    finished = np.zeros(n, bool)
    for _ in range(max_steps):
        actions = policy(np.asarray(obs))
        if low_high is not None:
            actions = np.clip(actions, *low_high)
        obs, rewards, terminated, truncated, _ = envs.step(actions)
        live = ~finished
        returns[live] += np.asarray(rewards, np.float64)[live]
        lengths[live] += 1
        finished |= live & (np.asarray(terminated) | np.asarray(truncated))
        if finished.all():
            break
    return returns.tolist(), lengths.tolist()
