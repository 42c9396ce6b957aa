"""Tier (a) tests of rl_core.preference.bradley_terry_loss against hand computation in python floats."""

import math

import numpy as np
import pytest
import torch

from rl_core.preference import bradley_terry_loss, preference_accuracy


def _naive_bt(chosen, rejected, margins, center_coef):
    n = len(chosen)
    bt = sum(math.log(1.0 + math.exp(-(c - r - m))) for c, r, m in zip(chosen, rejected, margins)) / n
    center = sum((c + r) ** 2 for c, r in zip(chosen, rejected)) / n
    return bt + center_coef * center, bt, center


def _case(n, seed):
    rng = np.random.default_rng(seed)
    return rng.normal(size=n).tolist(), rng.normal(size=n).tolist(), rng.uniform(0, 1, size=n).tolist()


@pytest.mark.parametrize("n", [1, 4, 17])
@pytest.mark.parametrize("center_coef", [0.0, 0.01, 0.5])
@pytest.mark.parametrize("with_margin", [False, True])
def test_bt_loss_matches_hand_computation(n, center_coef, with_margin):
    c, r, m = _case(n, n)
    margins = m if with_margin else [0.0] * n
    expect, expect_bt, expect_center = _naive_bt(c, r, margins, center_coef)
    loss, stats = bradley_terry_loss(torch.tensor(c, dtype=torch.float64), torch.tensor(r, dtype=torch.float64),
                                     margin=torch.tensor(m, dtype=torch.float64) if with_margin else None,
                                     center_coef=center_coef)
    assert loss.dim() == 0
    assert float(loss) == pytest.approx(expect, rel=1e-12)
    assert stats["loss"] == pytest.approx(expect, rel=1e-12)
    assert stats["bt_loss"] == pytest.approx(expect_bt, rel=1e-12)
    assert stats["center_loss"] == pytest.approx(expect_center, rel=1e-12)
    assert stats["margin"] == pytest.approx(sum(a - b for a, b in zip(c, r)) / n, rel=1e-12, abs=1e-15)
    every = c + r
    assert stats["mean_reward"] == pytest.approx(sum(every) / len(every), abs=1e-12)
    assert stats["min_reward"] == pytest.approx(min(every))
    assert stats["max_reward"] == pytest.approx(max(every))
    assert stats["chosen_reward"] == pytest.approx(sum(c) / n)
    assert stats["rejected_reward"] == pytest.approx(sum(r) / n)


def test_scalar_margin_equals_constant_tensor():
    c, r, _ = _case(5, 0)
    a, _ = bradley_terry_loss(torch.tensor(c), torch.tensor(r), margin=0.3)
    b, _ = bradley_terry_loss(torch.tensor(c), torch.tensor(r), margin=torch.full((5,), 0.3))
    assert float(a) == pytest.approx(float(b))


def test_equal_rewards_give_ln2_and_gradient_sign():
    x = torch.zeros(3, requires_grad=True)
    y = torch.zeros(3, requires_grad=True)
    loss, stats = bradley_terry_loss(x, y)
    assert float(loss.detach()) == pytest.approx(math.log(2.0))
    loss.backward()
    # d/dc of -log sigmoid(c - r) = -(1 - sigmoid(0)) / B: pushes chosen up and rejected down.
    assert torch.allclose(x.grad, torch.full((3,), -0.5 / 3))
    assert torch.allclose(y.grad, torch.full((3,), 0.5 / 3))
    assert stats["accuracy"] == 0.0  # ties count as wrong, as in TRL


def test_accuracy_metric_counts_pairs_ranked_right():
    chosen = torch.tensor([1.0, 0.0, 2.0, -1.0, 0.5])
    rejected = torch.tensor([0.0, 1.0, 1.0, -2.0, 0.5])
    naive = sum(1 for a, b in zip(chosen.tolist(), rejected.tolist()) if a > b) / 5
    assert preference_accuracy(chosen, rejected) == pytest.approx(naive) == pytest.approx(0.6)
    _, stats = bradley_terry_loss(chosen, rejected)
    assert stats["accuracy"] == pytest.approx(0.6)


def test_extreme_rewards_are_finite_and_inputs_untouched():
    c = torch.tensor([500.0, -500.0])
    r = torch.tensor([-500.0, 500.0])
    c0, r0 = c.clone(), r.clone()
    loss, _ = bradley_terry_loss(c, r, center_coef=0.1)
    assert torch.isfinite(loss)
    assert float(loss) == pytest.approx(1000.0 / 2)
    assert torch.equal(c, c0) and torch.equal(r, r0)


def test_centring_gradient_pulls_towards_zero():
    c = torch.tensor([2.0], requires_grad=True)
    r = torch.tensor([1.0], requires_grad=True)
    loss_plain, _ = bradley_terry_loss(c, r)
    g_plain = torch.autograd.grad(loss_plain, c)[0]
    loss_c, _ = bradley_terry_loss(c, r, center_coef=1.0)
    g_c = torch.autograd.grad(loss_c, c)[0]
    assert float(g_c - g_plain) == pytest.approx(2 * (2.0 + 1.0))


def test_shape_errors():
    with pytest.raises(ValueError, match=r"\[B\]"):
        bradley_terry_loss(torch.zeros(3), torch.zeros(4))
    with pytest.raises(ValueError, match=r"\[B\]"):
        bradley_terry_loss(torch.zeros(3, 1), torch.zeros(3, 1))
    with pytest.raises(ValueError, match="center_coef"):
        bradley_terry_loss(torch.zeros(3), torch.zeros(3), center_coef=-1.0)


def test_math_module_imports_only_torch():
    import subprocess
    import sys

    code = ("import sys, rl_core.preference; bad = [m for m in ('transformers', 'rlhf', 'trl') if m in sys.modules];"
            " sys.exit(1 if bad else 0)")
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0
