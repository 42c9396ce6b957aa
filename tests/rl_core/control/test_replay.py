"""The replay buffer: ring order, uniform sampling with the caller's generator, exact state round trip."""

import numpy as np
import pytest
import torch

from rl_core.control.replay import ReplayBuffer


def _fill(buf, start, n):
    obs = np.arange(start, start + n, dtype=np.float32)[:, None].repeat(3, 1)
    buf.add(obs, torch.arange(start, start + n), np.arange(start, start + n, dtype=np.float64), obs + 0.5,
            np.arange(start, start + n) % 2 == 0)


def test_ring_overwrites_the_oldest_rows():
    buf = ReplayBuffer(5, 3, (), torch.int64)
    _fill(buf, 0, 3)
    assert len(buf) == 3 and buf.pos == 3
    _fill(buf, 3, 4)  # rows 0..6 into capacity 5: 5 and 6 overwrite 0 and 1
    assert len(buf) == 5 and buf.pos == 2
    assert sorted(buf.rewards.tolist()) == [2.0, 3.0, 4.0, 5.0, 6.0]
    assert buf.obs[0, 0] == 5 and buf.next_obs[1, 0] == 6.5 and buf.actions[1] == 6
    assert buf.terminated.tolist() == [0.0, 1.0, 1.0, 0.0, 1.0]  # 5, 6, 2, 3, 4 -> even ones terminated


def test_sample_rows_are_whole_transitions_and_reproducible():
    buf = ReplayBuffer(100, 3, (), torch.int64)
    _fill(buf, 0, 40)
    a = buf.sample(64, torch.Generator().manual_seed(3))
    b = buf.sample(64, torch.Generator().manual_seed(3))
    assert all(torch.equal(a[k], b[k]) for k in a)
    idx = a["rewards"].long()
    assert torch.equal(a["obs"][:, 0], idx.float()) and torch.equal(a["actions"], idx)
    assert torch.equal(a["next_obs"][:, 0], idx.float() + 0.5)
    assert torch.equal(a["terminated"], (idx % 2 == 0).float())
    assert int(idx.max()) < 40  # never an unfilled row


def test_sampling_is_uniform():
    buf = ReplayBuffer(10, 3, (), torch.int64)
    _fill(buf, 0, 10)
    counts = torch.bincount(buf.sample(20_000, torch.Generator().manual_seed(0))["actions"], minlength=10)
    assert counts.min() > 1800 and counts.max() < 2200


def test_state_dict_round_trip_continues_identically():
    buf = ReplayBuffer(8, 3, (2,), torch.float32)
    rng = np.random.default_rng(0)
    for _ in range(3):
        buf.add(rng.normal(size=(4, 3)), torch.tensor(rng.normal(size=(4, 2)), dtype=torch.float32),
                rng.normal(size=4), rng.normal(size=(4, 3)), rng.random(4) < 0.5)
    other = ReplayBuffer(8, 3, (2,), torch.float32)
    other.load_state_dict(buf.state_dict())
    assert (other.pos, other.size) == (buf.pos, buf.size)
    g1, g2 = torch.Generator().manual_seed(1), torch.Generator().manual_seed(1)
    a, b = buf.sample(16, g1), other.sample(16, g2)
    assert all(torch.equal(a[k], b[k]) for k in a)
    with pytest.raises(ValueError, match="capacity"):
        ReplayBuffer(9, 3, (2,), torch.float32).load_state_dict(buf.state_dict())
