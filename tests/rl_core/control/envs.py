"""Tiny deterministic environments for the control tests, registered on import.

``RlhfTest/Count-v0``: observation ``[episode, t]`` (this sub-env's episode counter and the step
within the episode), reward ``10 * episode + t`` for the step that reaches ``t``; odd episodes
TERMINATE when t reaches 3, even ones run into the time limit and are TRUNCATED at t = 5. So every
transition, its reward and its true next observation are known in closed form, whatever the actions.

``RlhfTest/Box-v0``: a 1-D Box action in [-0.1, 0.1]; remembers every action it receives.

``RlhfTest/MultiDiscrete-v0``: an action space the agents do not support.

``RlhfTest/NaN-v0`` (Discrete) and ``RlhfTest/NaNBox-v0`` (Box): observations fine, every reward NaN.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

TERMINATE_AT = 3
TRUNCATE_AT = 5


class CountEnv(gym.Env):
    observation_space = spaces.Box(-np.inf, np.inf, (2,), np.float32)
    action_space = spaces.Discrete(2)

    def __init__(self) -> None:
        self.episode, self.t = 0, 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.episode += 1
        self.t = 0
        return np.array([self.episode, 0], np.float32), {}

    def step(self, action):
        self.t += 1
        reward = float(10 * self.episode + self.t)
        terminated = self.episode % 2 == 1 and self.t == TERMINATE_AT
        return np.array([self.episode, self.t], np.float32), reward, terminated, False, {}


class BoxEnv(gym.Env):
    observation_space = spaces.Box(-1.0, 1.0, (3,), np.float32)
    action_space = spaces.Box(-0.1, 0.1, (1,), np.float32)

    def __init__(self) -> None:
        self.received: list[np.ndarray] = []
        self.t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self.np_random.uniform(-1, 1, 3).astype(np.float32), {}

    def step(self, action):
        self.received.append(np.array(action, copy=True))
        self.t += 1
        obs = self.np_random.uniform(-1, 1, 3).astype(np.float32)
        return obs, -float(np.square(action).sum()), False, self.t >= 7, {}


class MultiDiscreteEnv(gym.Env):
    observation_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
    action_space = spaces.MultiDiscrete([2, 3])

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(2, np.float32), {}

    def step(self, action):
        return np.zeros(2, np.float32), 0.0, True, False, {}


class NaNEnv(gym.Env):
    observation_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
    action_space = spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self.np_random.uniform(-1, 1, 2).astype(np.float32), {}

    def step(self, action):
        self.t += 1
        return self.np_random.uniform(-1, 1, 2).astype(np.float32), float("nan"), False, self.t >= 20, {}


class NaNBoxEnv(NaNEnv):
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)


def _register(env_id: str, entry_point: str, **kwargs) -> None:
    if env_id not in gym.registry:
        gym.register(id=env_id, entry_point=entry_point, **kwargs)


_register("RlhfTest/Count-v0", f"{__name__}:CountEnv", max_episode_steps=TRUNCATE_AT)
_register("RlhfTest/Box-v0", f"{__name__}:BoxEnv")
_register("RlhfTest/MultiDiscrete-v0", f"{__name__}:MultiDiscreteEnv")
_register("RlhfTest/NaN-v0", f"{__name__}:NaNEnv")
_register("RlhfTest/NaNBox-v0", f"{__name__}:NaNBoxEnv")
