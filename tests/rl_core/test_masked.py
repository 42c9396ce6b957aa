"""Tier (a) tests of rl_core.masked against naive loops over python floats."""

import math

import numpy as np
import pytest
import torch

from rl_core.masked import explained_variance, masked_mean, masked_sum, masked_var, masked_whiten

SHAPES = [(7,), (3, 11), (5, 1)]


def _case(shape, seed, with_mask=True):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=shape)
    m = (rng.random(shape) < 0.7).astype(np.float64) if with_mask else np.ones(shape)
    m.reshape(-1)[0] = 1.0  # at least one real element
    return x, m


def _flat(a):
    return [float(v) for v in np.asarray(a).reshape(-1)]


def _naive_sum(xs, ms):
    return sum(x for x, m in zip(xs, ms) if m)


def _naive_mean(xs, ms):
    n = sum(1 for m in ms if m)
    return _naive_sum(xs, ms) / max(n, 1)


def _naive_var(xs, ms, unbiased):
    vals = [x for x, m in zip(xs, ms) if m]
    n = len(vals)
    if n == 0:
        return 0.0
    mu = sum(vals) / n
    ss = sum((v - mu) ** 2 for v in vals)
    if unbiased:
        return ss / (n - 1) if n > 1 else 0.0
    return ss / n


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("with_mask", [True, False])
def test_sum_mean_all_dims(shape, with_mask):
    x, m = _case(shape, 0, with_mask)
    xt, mt = torch.tensor(x), torch.tensor(m) if with_mask else None
    xs, ms = _flat(x), _flat(m)
    assert masked_sum(xt, mt).item() == pytest.approx(_naive_sum(xs, ms), abs=1e-12)
    assert masked_mean(xt, mt).item() == pytest.approx(_naive_mean(xs, ms), abs=1e-12)


@pytest.mark.parametrize("shape", [(3, 11), (5, 1)])
def test_mean_over_last_dim(shape):
    x, m = _case(shape, 1)
    got = masked_mean(torch.tensor(x), torch.tensor(m), dim=-1)
    want = [_naive_mean(list(x[b]), list(m[b])) for b in range(shape[0])]
    np.testing.assert_allclose(got.numpy(), want, atol=1e-12)
    got_sum = masked_sum(torch.tensor(x), torch.tensor(m), dim=1)
    np.testing.assert_allclose(got_sum.numpy(), [_naive_sum(list(x[b]), list(m[b])) for b in range(shape[0])])


def test_bool_and_broadcast_mask():
    x = torch.arange(6.0, dtype=torch.float64).reshape(2, 3)
    row_mask = torch.tensor([[True], [False]])  # [B, 1] broadcasts along time
    assert masked_mean(x, row_mask).item() == pytest.approx(1.0)
    assert masked_sum(x, row_mask, dim=-1).tolist() == [3.0, 0.0]


def test_empty_selection_is_zero_and_masked_nan_does_not_leak():
    x = torch.tensor([[1.0, float("nan"), float("inf")]])
    m = torch.tensor([[1.0, 0.0, 0.0]])
    assert masked_mean(x, m).item() == 1.0
    assert masked_mean(x, torch.zeros_like(m)).item() == 0.0
    assert masked_var(x, m).item() == 0.0
    w = masked_whiten(x, m)
    assert torch.isfinite(w).all() and w[0, 1] == 0 and w[0, 2] == 0


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("unbiased", [True, False])
def test_var(shape, unbiased):
    x, m = _case(shape, 2)
    got = masked_var(torch.tensor(x), torch.tensor(m), unbiased=unbiased).item()
    assert got == pytest.approx(_naive_var(_flat(x), _flat(m), unbiased), abs=1e-12)


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("shift_mean", [True, False])
def test_whiten(shape, shift_mean):
    x, m = _case(shape, 3)
    xt, mt = torch.tensor(x), torch.tensor(m)
    x0, m0 = xt.clone(), mt.clone()
    got = masked_whiten(xt, mt, shift_mean=shift_mean, eps=1e-8)
    xs, ms = _flat(x), _flat(m)
    mu, var = _naive_mean(xs, ms), _naive_var(xs, ms, True)
    want = [
        ((v - mu) / math.sqrt(var + 1e-8) + (0.0 if shift_mean else mu)) if k else 0.0
        for v, k in zip(xs, ms)
    ]
    np.testing.assert_allclose(got.reshape(-1).numpy(), want, atol=1e-10)
    assert (got[mt == 0] == 0).all()
    assert torch.equal(xt, x0) and torch.equal(mt, m0)  # inputs untouched
    if shift_mean and sum(ms) > 1:
        assert masked_mean(got, mt).item() == pytest.approx(0.0, abs=1e-10)
        assert masked_var(got, mt).item() == pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize("with_mask", [True, False])
def test_explained_variance(with_mask):
    rng = np.random.default_rng(4)
    ret = rng.normal(size=(3, 11))
    val = ret + 0.3 * rng.normal(size=(3, 11))
    m = (rng.random((3, 11)) < 0.7).astype(float) if with_mask else np.ones((3, 11))
    rs, vs, ms = _flat(ret), _flat(val), _flat(m)
    want = 1 - _naive_var([r - v for r, v in zip(rs, vs)], ms, False) / _naive_var(rs, ms, False)
    got = explained_variance(torch.tensor(val), torch.tensor(ret), torch.tensor(m) if with_mask else None)
    assert isinstance(got, float) and got == pytest.approx(want, abs=1e-10)


def test_explained_variance_edge_cases():
    r = torch.tensor([1.0, 2.0, 3.0])
    assert explained_variance(r, r) == pytest.approx(1.0)
    assert explained_variance(torch.zeros(3), torch.ones(3)) != explained_variance(torch.zeros(3), torch.ones(3))
    assert math.isnan(explained_variance(r, r, torch.zeros(3)))
    assert explained_variance(torch.full((3,), 2.0), r) == pytest.approx(0.0)


@pytest.mark.parametrize("dim", [None, 0, -1, (0, 1)])
def test_unmasked_mean_is_the_all_ones_mask_bit_for_bit(dim):
    """``mask=None`` takes a shortcut (no all-true mask): the same value and gradient, to the bit, as an all-ones
    mask, and 0 on an empty tensor."""
    x = torch.randn(6, 9, dtype=torch.float32, requires_grad=True)
    ones = torch.ones(6, 9)
    a = masked_mean(x, None, dim)
    b = masked_mean(x, ones, dim)
    assert torch.equal(a, b)
    (ga,) = torch.autograd.grad((a * torch.arange(a.numel()).reshape(a.shape)).sum(), x)
    (gb,) = torch.autograd.grad((b * torch.arange(b.numel()).reshape(b.shape)).sum(), x)
    assert torch.equal(ga, gb)
    assert float(masked_mean(torch.zeros(0))) == 0.0
