"""Tier (a) tests of rl_core.kl: estimators vs exact KL by Monte Carlo, shaped rewards vs a loop,
controller update rules."""

import math

import numpy as np
import pytest
import torch

from rl_core.kl import (
    AdaptiveKLController,
    FixedKLController,
    kl_estimate,
    kl_shaped_rewards,
    ppo_penalty_coef_update,
)


def _naive_k(lp, ref, kind):
    logr = ref - lp
    return {"k1": -logr, "k2": 0.5 * logr * logr, "k3": (math.exp(logr) - 1) - logr}[kind]


@pytest.mark.parametrize("kind", ["k1", "k2", "k3"])
def test_estimators_match_formulas(kind):
    rng = np.random.default_rng(0)
    lp, ref = rng.normal(size=(3, 11)) - 2, rng.normal(size=(3, 11)) - 2
    got = kl_estimate(torch.tensor(lp), torch.tensor(ref), kind)
    want = [[_naive_k(a, b, kind) for a, b in zip(ra, rb)] for ra, rb in zip(lp, ref)]
    np.testing.assert_allclose(got.numpy(), want, atol=1e-12)


def test_bad_kind():
    with pytest.raises(ValueError):
        kl_estimate(torch.zeros(2), torch.zeros(2), "k4")


def test_k2_k3_nonnegative_and_zero_at_equality():
    logr = torch.linspace(-20, 5, 1001, dtype=torch.float64)
    lp = torch.zeros_like(logr)
    assert (kl_estimate(lp, logr, "k3") >= 0).all()
    assert (kl_estimate(lp, logr, "k2") >= 0).all()
    for kind in ("k1", "k2", "k3"):
        assert (kl_estimate(lp, lp, kind) == 0).all()


@pytest.mark.parametrize("seed", [0, 1])
def test_k1_k3_unbiased_by_monte_carlo(seed):
    """Samples from pi: mean k1 and mean k3 converge to the exact KL(pi || ref)."""
    g = torch.Generator().manual_seed(seed)
    pi = torch.softmax(torch.randn(6, generator=g, dtype=torch.float64), 0)
    ref = torch.softmax(0.5 * torch.randn(6, generator=g, dtype=torch.float64), 0)
    exact = float((pi * (pi.log() - ref.log())).sum())
    n = 200_000
    x = torch.multinomial(pi, n, replacement=True, generator=g)
    lp, rlp = pi.log()[x], ref.log()[x]
    for kind in ("k1", "k3"):
        k = kl_estimate(lp, rlp, kind)
        se = float(k.std()) / math.sqrt(n)
        assert abs(float(k.mean()) - exact) < 5 * se + 1e-9, kind
    # k2 is biased but close when pi ~ ref
    near = torch.softmax(pi.log() + 0.05 * torch.randn(6, generator=g, dtype=torch.float64), 0)
    exact_near = float((pi * (pi.log() - near.log())).sum())
    k2 = kl_estimate(lp, near.log()[x], "k2").mean()
    assert float(k2) == pytest.approx(exact_near, rel=0.1)


def naive_shaped(scores, lp, ref, mask, kl_coef, kind):
    rewards, kls, non_scores = [], [], []
    for b in range(len(lp)):
        T = len(lp[b])
        row = [0.0] * T
        real = [t for t in range(T) if mask[b][t]]
        kl_sum, ns_sum = 0.0, 0.0
        for t in real:
            k = _naive_k(lp[b][t], ref[b][t], kind)
            row[t] = -kl_coef * k
            kl_sum += k
            ns_sum += -kl_coef * k
        if real:
            row[real[-1]] += scores[b]
        rewards.append(row)
        kls.append(kl_sum)
        non_scores.append(ns_sum)
    stats = {"kl": sum(kls) / len(kls), "non_score_reward": sum(non_scores) / len(kls),
             "scores": sum(scores) / len(scores)}
    return rewards, stats


@pytest.mark.parametrize("kind", ["k1", "k2", "k3"])
@pytest.mark.parametrize("kl_coef", [0.0, 0.05, 1.0])
def test_kl_shaped_rewards_matches_loop(kind, kl_coef):
    rng = np.random.default_rng(3)
    B, T = 5, 9
    lp, ref = rng.normal(size=(B, T)) - 1, rng.normal(size=(B, T)) - 1
    scores = rng.normal(size=B)
    mask = np.ones((B, T))
    mask[0, 6:] = 0  # trailing padding
    mask[1, :] = 0  # empty response: no score, no KL
    mask[2, [2, 5, 8]] = 0  # holes; last real token is 7
    mask[3, 0:] = 0
    mask[3, 0] = 1  # a single real token
    inputs = [torch.tensor(a) for a in (scores, lp, ref, mask)]
    copies = [x.clone() for x in inputs]
    got, stats = kl_shaped_rewards(*inputs[:3], inputs[3], kl_coef, kind)
    want, want_stats = naive_shaped(list(scores), lp.tolist(), ref.tolist(), mask.tolist(), kl_coef, kind)
    np.testing.assert_allclose(got.numpy(), want, atol=1e-12)
    assert set(stats) == {"kl", "non_score_reward", "scores"}
    for k in stats:
        assert isinstance(stats[k], float) and stats[k] == pytest.approx(want_stats[k], abs=1e-10)
    assert (got[torch.tensor(mask) == 0] == 0).all()  # nothing on padding
    assert got[1].abs().sum() == 0
    for x, c in zip(inputs, copies):
        assert torch.equal(x, c)


def test_score_only_on_last_real_token_and_nothing_after():
    lp = torch.zeros(2, 6)
    ref = torch.full((2, 6), -0.5)
    mask = torch.tensor([[1, 1, 1, 0, 0, 0], [1, 1, 1, 1, 1, 1]], dtype=torch.bool)
    rewards, _ = kl_shaped_rewards(torch.tensor([3.0, -2.0]), lp, ref, mask, kl_coef=0.1, kind="k1")
    per_token = -0.1 * 0.5
    assert rewards[0].tolist() == pytest.approx([per_token, per_token, per_token + 3.0, 0, 0, 0])
    assert rewards[1].tolist() == pytest.approx([per_token] * 5 + [per_token - 2.0])
    # mask=None: every token real, score on the final one; [T] input works too
    r_none, _ = kl_shaped_rewards(torch.tensor(1.0), torch.zeros(4), torch.zeros(4), None, 0.1)
    assert r_none.tolist() == [0.0, 0.0, 0.0, 1.0]


def test_fixed_controller():
    c = FixedKLController(0.05)
    c.update(10.0, 1000)
    assert c.value == 0.05


@pytest.mark.parametrize("current", [0.0, 1.0, 5.9, 6.0, 6.5, 100.0])
def test_adaptive_controller_rule(current):
    init, target, horizon, n_steps = 0.2, 6.0, 10000, 256
    c = AdaptiveKLController(init, target, horizon)
    c.update(current, n_steps)
    err = current / target - 1
    err = 0.2 if err > 0.2 else (-0.2 if err < -0.2 else err)
    assert c.value == pytest.approx(init * (1 + err * n_steps / horizon), rel=1e-12)
    # repeated updates compound multiplicatively
    c.update(current, n_steps)
    assert c.value == pytest.approx(init * (1 + err * n_steps / horizon) ** 2, rel=1e-12)


def test_adaptive_controller_direction():
    up, down = AdaptiveKLController(0.1, 1.0, 100), AdaptiveKLController(0.1, 1.0, 100)
    up.update(3.0, 10)
    down.update(0.1, 10)
    assert up.value > 0.1 > down.value


@pytest.mark.parametrize(
    "kl, want", [(0.001, 0.5), (0.01 / 1.5 - 1e-9, 0.5), (0.01, 1.0), (0.0149, 1.0), (0.0151, 2.0), (1.0, 2.0)]
)
def test_ppo_penalty_coef_update(kl, want):
    assert ppo_penalty_coef_update(1.0, kl, 0.01) == want
