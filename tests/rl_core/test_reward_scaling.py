"""Tier (a) tests of rl_core.advantages.scaled_group_advantages and combine_rewards against naive loops,
written from TRL 1.20's GRPOTrainer formulas (scale_rewards, multi_objective_aggregation)."""

import math

import numpy as np
import pytest
import torch

from rl_core.advantages import REWARD_SCALINGS, combine_rewards, group_advantages, scaled_group_advantages


def _std(xs):
    mu = sum(xs) / len(xs)
    return math.sqrt(sum((x - mu) ** 2 for x in xs) / (len(xs) - 1))


def naive_scaled(scores, G, scale, eps):
    sd_all = _std(scores)
    out = []
    for g in range(len(scores) // G):
        s = scores[g * G:(g + 1) * G]
        mu = sum(s) / G
        sd = {"group": _std(s), "batch": sd_all}.get(scale)
        out += [(x - mu) / (sd + eps) if sd is not None else x - mu for x in s]
    return out


@pytest.mark.parametrize("scale", REWARD_SCALINGS)
@pytest.mark.parametrize("G", [2, 4])
def test_scaled_group_advantages_match_loop(scale, G):
    rng = np.random.default_rng(G)
    scores = rng.normal(size=3 * G) * 2 + 1
    scores[:G] = 0.5  # a uniform group: advantages 0 in every mode (no division blow-up with eps)
    got = scaled_group_advantages(torch.tensor(scores), G, scale)
    np.testing.assert_allclose(got.numpy(), naive_scaled(scores.tolist(), G, scale, 1e-4), rtol=1e-12, atol=1e-12)
    assert got[:G].abs().max() == 0


def test_group_scale_is_group_advantages_and_bad_scale():
    s = torch.randn(12, dtype=torch.float64)
    assert torch.equal(scaled_group_advantages(s, 4, "group", eps=1e-8), group_advantages(s, 4))
    with pytest.raises(ValueError, match="scale"):
        scaled_group_advantages(s, 4, "std")


def test_batch_scaling_differs_from_group_scaling():
    s = torch.tensor([0.0, 1.0, 10.0, 30.0], dtype=torch.float64)
    g = scaled_group_advantages(s, 2, "group")
    b = scaled_group_advantages(s, 2, "batch")
    assert g[0].item() == pytest.approx(g[2].item(), rel=1e-3)  # both groups scaled to unit std
    assert abs(b[2].item()) > 10 * abs(b[0].item())  # batch scaling keeps the groups' relative spread


@pytest.mark.parametrize("group_size", [None, 3])
def test_combine_rewards_match_loop(group_size):
    rng = np.random.default_rng(0)
    N, K = 6, 3
    r = rng.normal(size=(N, K)) * np.array([1.0, 10.0, 0.1])
    w = [1.0, -0.5, 2.0]
    got = combine_rewards(torch.tensor(r), w, "sum_then_normalize")
    np.testing.assert_allclose(got.numpy(), [sum(w[k] * r[i][k] for k in range(K)) for i in range(N)], rtol=1e-12)
    got = combine_rewards(torch.tensor(r), w, "normalize_then_sum", group_size=group_size)
    G = N if group_size is None else group_size
    want = []
    for i in range(N):
        g0 = (i // G) * G
        total = 0.0
        for k in range(K):
            col = [r[j][k] for j in range(g0, g0 + G)]
            mu = sum(col) / G
            total += w[k] * (r[i][k] - mu) / (_std(col) + 1e-4)
        want.append(total)
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-10)


def test_normalize_then_sum_removes_scale():
    """Scaling one reward by 1000 changes the weighted sum but not the normalised one."""
    r = torch.randn(8, 2, dtype=torch.float64)
    big = r * torch.tensor([1.0, 1000.0], dtype=torch.float64)
    a = combine_rewards(r, [1.0, 1.0], "normalize_then_sum")
    b = combine_rewards(big, [1.0, 1.0], "normalize_then_sum")
    torch.testing.assert_close(a, b, rtol=1e-3, atol=1e-3)
    assert not torch.allclose(combine_rewards(r, None), combine_rewards(big, None))
    with pytest.raises(ValueError, match="weights"):
        combine_rewards(r, [1.0])
    with pytest.raises(ValueError, match="aggregation"):
        combine_rewards(r, None, "mean")
