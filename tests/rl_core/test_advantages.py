"""Tier (a) tests of rl_core.advantages: naive loops written here, plus the GAE identities."""

import zlib

import numpy as np
import pytest
import torch

from rl_core.advantages import gae, group_advantages, leave_one_out_advantages, reward_to_go

GAMMAS = [0.0, 0.9, 0.99, 1.0]
LAMS = [0.0, 0.5, 0.95, 1.0]
SHAPES = [(7,), (3, 11), (5, 1)]
PATTERNS = ["none", "ends", "ends_mask"]


def _case(shape, pattern, seed=0):
    """Random rollout; flags as float for "ends", bool for "ends_mask"; mask with holes and padding."""
    rng = np.random.default_rng(zlib.crc32(repr((shape, pattern, seed)).encode()))
    r, v, nv = (rng.normal(size=shape) for _ in range(3))
    if pattern == "none":
        term = np.zeros(shape, bool)
        trunc = np.zeros(shape, bool)
    else:
        term = rng.random(shape) < 0.25
        trunc = (rng.random(shape) < 0.25) & ~term
    done = term | trunc
    mask = None
    if pattern == "ends_mask":
        mask = rng.random(shape) < 0.8
        mask[..., -1] = False  # trailing padding
        if mask.ndim == 2 and shape[1] > 3:
            mask[0, 3:] = False
    return dict(r=r, v=v, nv=nv, term=term, trunc=trunc, done=done, mask=mask)


def _rows(a):
    a = np.asarray(a)
    return [[float(x) for x in row] for row in (a[None] if a.ndim == 1 else a)]


def _t(a, as_bool):
    t = torch.tensor(np.asarray(a))
    return t if as_bool else t.to(torch.float64)


def naive_gae(r, v, nv, term, done, mask, gamma, lam):
    advs, rets = [], []
    for b in range(len(r)):
        T = len(r[b])
        a_next = 0.0
        adv, ret = [0.0] * T, [0.0] * T
        for t in reversed(range(T)):
            if not mask[b][t]:
                a_next = 0.0
                continue
            delta = r[b][t] + gamma * (1 - term[b][t]) * nv[b][t] - v[b][t]
            a_next = delta + gamma * lam * (1 - done[b][t]) * a_next
            adv[t] = a_next
            ret[t] = a_next + v[b][t]
        advs.append(adv)
        rets.append(ret)
    return advs, rets


def naive_rtg(r, gamma, done, last):
    out = []
    for b in range(len(r)):
        g = last[b]
        row = [0.0] * len(r[b])
        for t in reversed(range(len(r[b]))):
            g = r[b][t] + gamma * (1 - done[b][t]) * g
            row[t] = g
        out.append(row)
    return out


@pytest.mark.parametrize("pattern", PATTERNS)
@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("lam", LAMS)
@pytest.mark.parametrize("gamma", GAMMAS)
def test_gae_matches_naive_loop(gamma, lam, shape, pattern):
    c = _case(shape, pattern)
    as_bool = pattern == "ends_mask"
    inputs = dict(
        rewards=_t(c["r"], False),
        values=_t(c["v"], False),
        next_values=_t(c["nv"], False),
        terminated=_t(c["term"], as_bool),
        done=_t(c["done"], as_bool),
        mask=None if c["mask"] is None else _t(c["mask"], as_bool),
    )
    copies = {k: (None if x is None else x.clone()) for k, x in inputs.items()}
    adv, ret = gae(gamma=gamma, lam=lam, **inputs)
    mask_rows = _rows(np.ones(shape) if c["mask"] is None else c["mask"])
    want_adv, want_ret = naive_gae(
        _rows(c["r"]), _rows(c["v"]), _rows(c["nv"]), _rows(c["term"]), _rows(c["done"]), mask_rows, gamma, lam
    )
    assert adv.shape == shape and ret.shape == shape
    np.testing.assert_allclose(np.atleast_2d(adv.numpy()), want_adv, atol=1e-10)
    np.testing.assert_allclose(np.atleast_2d(ret.numpy()), want_ret, atol=1e-10)
    for k, x in inputs.items():  # never modified in place
        assert x is None or torch.equal(x, copies[k])


@pytest.mark.parametrize("pattern", PATTERNS)
@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("gamma", GAMMAS)
def test_reward_to_go_matches_naive_loop(gamma, shape, pattern):
    c = _case(shape, pattern)
    rows = _rows(c["r"])
    last = np.random.default_rng(1).normal(size=shape[:-1])
    got = reward_to_go(_t(c["r"], False), gamma, _t(c["done"], pattern == "ends_mask"), torch.tensor(last))
    want = naive_rtg(rows, gamma, _rows(c["done"]), [float(x) for x in np.atleast_1d(last)])
    np.testing.assert_allclose(np.atleast_2d(got.numpy()), want, atol=1e-10)
    # defaults: no done, last = 0
    got0 = reward_to_go(_t(c["r"], False), gamma)
    want0 = naive_rtg(rows, gamma, _rows(np.zeros(shape)), [0.0] * len(rows))
    np.testing.assert_allclose(np.atleast_2d(got0.numpy()), want0, atol=1e-10)


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("gamma", GAMMAS)
def test_gae_lambda_one_is_monte_carlo_return_minus_value(gamma, shape):
    """lam=1: A_t = (bootstrapped Monte-Carlo return) - V(s_t), when next_values are consistent."""
    c = _case(shape, "ends", seed=7)
    v, done, term = c["v"], c["done"], c["term"]
    nv = c["nv"].copy()
    # next_values[t] == values[t+1] inside an episode (a consistent critic); arbitrary at episode ends.
    inner = ~done[..., :-1]
    nv[..., :-1] = np.where(inner, v[..., 1:], nv[..., :-1])
    adv, ret = gae(
        torch.tensor(c["r"]), torch.tensor(v), torch.tensor(nv), torch.tensor(term), torch.tensor(done), gamma, 1.0
    )
    # Monte-Carlo: cut at every episode end and at the end of the window, bootstrapping gamma*V(s')
    # where the cut is a truncation (or the window end), not a termination.
    cut = done.copy()
    cut[..., -1] = True
    boot_rewards = c["r"] + gamma * (1 - term) * cut * nv
    mc = reward_to_go(torch.tensor(boot_rewards), gamma, torch.tensor(cut))
    torch.testing.assert_close(adv, mc - torch.tensor(v), atol=1e-10, rtol=0)
    torch.testing.assert_close(ret, mc, atol=1e-10, rtol=0)


@pytest.mark.parametrize("pattern", PATTERNS)
@pytest.mark.parametrize("gamma", GAMMAS)
def test_gae_lambda_zero_is_td_error(gamma, pattern):
    c = _case((3, 11), pattern)
    mask = None if c["mask"] is None else torch.tensor(c["mask"])
    adv, ret = gae(
        torch.tensor(c["r"]), torch.tensor(c["v"]), torch.tensor(c["nv"]),
        torch.tensor(c["term"]), torch.tensor(c["done"]), gamma, 0.0, mask,
    )
    td = c["r"] + gamma * (1 - c["term"]) * c["nv"] - c["v"]
    m = np.ones_like(td) if c["mask"] is None else c["mask"]
    np.testing.assert_allclose(adv.numpy(), td * m, atol=1e-12)
    np.testing.assert_allclose(ret.numpy(), (c["r"] + gamma * (1 - c["term"]) * c["nv"]) * m, atol=1e-12)


def test_truncation_bootstraps_termination_does_not():
    r = torch.tensor([[1.0, 1.0, 1.0]], dtype=torch.float64)
    v = torch.zeros_like(r)
    nv = torch.tensor([[0.0, 10.0, 10.0]], dtype=torch.float64)  # consistent: nv[0] == v[1]
    ends = torch.tensor([[False, True, False]])
    never = torch.zeros_like(ends)
    adv_trunc, _ = gae(r, v, nv, never, ends, 0.5, 1.0)  # truncated at t=1
    adv_term, _ = gae(r, v, nv, ends, ends, 0.5, 1.0)  # terminated at t=1
    # t=1: truncation bootstraps 0.5 * 10; termination does not. t=0 sees t=1 in both; t=2 is cut off.
    assert adv_trunc.tolist() == [[1 + 0.5 * (1 + 5), 1 + 5, 1 + 5]]
    assert adv_term.tolist() == [[1 + 0.5 * 1, 1, 1 + 5]]


def test_gae_masked_steps_cut_and_are_zero():
    r = torch.ones(1, 5, dtype=torch.float64)
    v = torch.zeros_like(r)
    mask = torch.tensor([[1, 1, 0, 1, 0]])
    adv, ret = gae(r, v, v, None, None, 1.0, 1.0, mask)
    assert adv.tolist() == [[2.0, 1.0, 0.0, 1.0, 0.0]]
    assert ret.tolist() == adv.tolist()


def naive_group(scores, g, normalize_std, eps):
    out = []
    for k in range(len(scores) // g):
        s = scores[k * g : (k + 1) * g]
        mu = sum(s) / g
        sd = (sum((x - mu) ** 2 for x in s) / (g - 1)) ** 0.5
        out += [(x - mu) / (sd + eps) if normalize_std else x - mu for x in s]
    return out


def naive_loo(scores, g):
    out = []
    for k in range(len(scores) // g):
        s = scores[k * g : (k + 1) * g]
        for i in range(g):
            out.append(s[i] - sum(s[j] for j in range(g) if j != i) / (g - 1))
    return out


@pytest.mark.parametrize("group_size", [2, 3, 8])
@pytest.mark.parametrize("normalize_std", [True, False])
def test_group_advantages(group_size, normalize_std):
    scores = np.random.default_rng(group_size).normal(size=4 * group_size)
    st = torch.tensor(scores)
    got = group_advantages(st, group_size, normalize_std=normalize_std, eps=1e-8)
    np.testing.assert_allclose(got.numpy(), naive_group(list(scores), group_size, normalize_std, 1e-8), atol=1e-10)
    assert torch.equal(st, torch.tensor(scores))


def test_group_advantages_constant_group_is_zero_and_errors():
    got = group_advantages(torch.tensor([1.0, 1.0, 0.0, 2.0]), 2)
    assert got[:2].tolist() == [0.0, 0.0]
    with pytest.raises(ValueError):
        group_advantages(torch.zeros(5), 2)
    with pytest.raises(ValueError):
        group_advantages(torch.zeros(4), 1)
    assert group_advantages(torch.zeros(4), 1, normalize_std=False).tolist() == [0.0] * 4


@pytest.mark.parametrize("group_size", [2, 3, 8])
def test_leave_one_out(group_size):
    scores = np.random.default_rng(10 + group_size).normal(size=3 * group_size)
    got = leave_one_out_advantages(torch.tensor(scores), group_size)
    np.testing.assert_allclose(got.numpy(), naive_loo(list(scores), group_size), atol=1e-10)


def test_leave_one_out_errors():
    with pytest.raises(ValueError):
        leave_one_out_advantages(torch.zeros(4), 1)
    with pytest.raises(ValueError):
        leave_one_out_advantages(torch.zeros(5), 2)
