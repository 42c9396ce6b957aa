"""A uniform replay buffer (Lin 1992; Mnih et al. 2015) of transitions ``(s, a, r, s', terminated)``.

``s'`` is the TRUE next observation (the final one at an episode end, not the reset one) and only
``terminated`` is stored: a time-limit truncation bootstraps from ``s'`` like any other step (see
:mod:`rl_core.offpolicy`). Storage is preallocated torch tensors of ``capacity`` rows, a ring that
overwrites the oldest rows once full; sampling draws indices uniformly with the caller's generator,
so a run is reproducible and ``state_dict``/``load_state_dict`` (the filled rows, the write position
and the size) make a resumed run sample exactly what the uninterrupted one would.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch


class ReplayBuffer:
    def __init__(self, capacity: int, obs_dim: int, action_shape: tuple[int, ...], action_dtype: torch.dtype):
        self.capacity = int(capacity)
        self.obs = torch.zeros(self.capacity, obs_dim)
        self.next_obs = torch.zeros(self.capacity, obs_dim)
        self.actions = torch.zeros((self.capacity, *action_shape), dtype=action_dtype)
        self.rewards = torch.zeros(self.capacity)
        self.terminated = torch.zeros(self.capacity)
        self.pos, self.size = 0, 0

    def __len__(self) -> int:
        return self.size

    def add(self, obs: np.ndarray, actions: np.ndarray | torch.Tensor, rewards: np.ndarray,
            next_obs: np.ndarray, terminated: np.ndarray) -> None:
        """Append a batch of n transitions (rows of the arrays), wrapping around at capacity."""
        n = len(rewards)
        if n == 0:
            return
        # a slice where the rows do not wrap (every step but one per lap): cheaper than an index tensor
        idx = slice(self.pos, self.pos + n) if self.pos + n <= self.capacity else \
            (self.pos + torch.arange(n)) % self.capacity
        self.obs[idx] = torch.as_tensor(np.asarray(obs, np.float32))
        self.next_obs[idx] = torch.as_tensor(np.asarray(next_obs, np.float32))
        self.actions[idx] = torch.as_tensor(actions).to(self.actions.dtype)
        self.rewards[idx] = torch.as_tensor(np.asarray(rewards, np.float32))
        self.terminated[idx] = torch.as_tensor(np.asarray(terminated, np.float32))
        self.pos = (self.pos + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """``batch_size`` transitions drawn uniformly with replacement: ``obs`` ``[B, obs_dim]``,
        ``actions``, ``rewards`` ``[B]``, ``next_obs``, ``terminated`` ``[B]`` (0/1 float)."""
        idx = torch.randint(0, self.size, (batch_size,), generator=generator)
        return {"obs": self.obs[idx], "actions": self.actions[idx], "rewards": self.rewards[idx],
                "next_obs": self.next_obs[idx], "terminated": self.terminated[idx]}

    def state_dict(self) -> dict[str, Any]:
        n = self.size
        return {"capacity": self.capacity, "pos": self.pos, "size": n,
                **{k: getattr(self, k)[:n].clone() for k in ("obs", "next_obs", "actions", "rewards", "terminated")}}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if int(state["capacity"]) != self.capacity:
            raise ValueError(f"replay buffer capacity {state['capacity']} in the checkpoint, {self.capacity} here")
        n = int(state["size"])
        for k in ("obs", "next_obs", "actions", "rewards", "terminated"):
            getattr(self, k)[:n] = state[k]
        self.pos, self.size = int(state["pos"]), n
