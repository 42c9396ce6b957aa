"""Tier (a) tests of rl_core.offpolicy: each function against a naive loop written here."""

import math

import numpy as np
import pytest
import torch

from rl_core.offpolicy import (
    clipped_double_q_target,
    deterministic_actor_loss,
    entropy_temperature_loss,
    linear_schedule,
    polyak_update,
    q_learning_target,
    q_regression_loss,
    soft_actor_loss,
    soft_q_target,
    target_policy_smoothing,
    td_target,
)

GAMMAS = [0.0, 0.9, 0.99, 1.0]


def _batch(seed, B=13, A=4):
    rng = np.random.default_rng(seed)
    return dict(r=rng.normal(size=B), term=rng.random(B) < 0.3, q=rng.normal(size=(B, A)),
                q_on=rng.normal(size=(B, A)), q1=rng.normal(size=B), q2=rng.normal(size=B),
                logp=rng.normal(size=B))


def _t(a):
    return torch.tensor(np.asarray(a))


@pytest.mark.parametrize("gamma", GAMMAS)
@pytest.mark.parametrize("as_bool", [True, False])
def test_td_target_bootstraps_unless_terminated(gamma, as_bool):
    c = _batch(1)
    term = _t(c["term"]) if as_bool else _t(c["term"].astype(float))
    got = td_target(_t(c["r"]), _t(c["q1"]), term, gamma)
    want = [c["r"][i] if c["term"][i] else c["r"][i] + gamma * c["q1"][i] for i in range(len(c["r"]))]
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-12)


@pytest.mark.parametrize("gamma", GAMMAS)
@pytest.mark.parametrize("double", [False, True])
def test_q_learning_target_naive(gamma, double):
    c = _batch(2)
    got = q_learning_target(_t(c["r"]), _t(c["q"]), _t(c["term"]), gamma,
                            next_q_online=_t(c["q_on"]) if double else None)
    want = []
    for i in range(len(c["r"])):
        row = list(c["q"][i])
        if double:
            online = list(c["q_on"][i])
            nxt = row[online.index(max(online))]
        else:
            nxt = max(row)
        want.append(c["r"][i] + (0.0 if c["term"][i] else gamma * nxt))
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-12)


def test_double_q_differs_from_max_when_networks_disagree():
    q_target = torch.tensor([[1.0, 5.0]])
    q_online = torch.tensor([[3.0, 0.0]])  # online prefers action 0, valued 1 by the target
    r, term = torch.zeros(1), torch.zeros(1)
    assert float(q_learning_target(r, q_target, term, 1.0)) == 5.0
    assert float(q_learning_target(r, q_target, term, 1.0, next_q_online=q_online)) == 1.0


@pytest.mark.parametrize("gamma", GAMMAS)
def test_clipped_double_q_and_soft_targets_naive(gamma):
    c = _batch(3)
    alpha = 0.3
    got_cd = clipped_double_q_target(_t(c["r"]), _t(c["q1"]), _t(c["q2"]), _t(c["term"]), gamma)
    got_soft = soft_q_target(_t(c["r"]), _t(c["q1"]), _t(c["q2"]), _t(c["logp"]), _t(c["term"]), gamma, alpha)
    for i in range(len(c["r"])):
        m = c["q1"][i] if c["q1"][i] < c["q2"][i] else c["q2"][i]
        boot = 0.0 if c["term"][i] else gamma
        assert got_cd[i].item() == pytest.approx(c["r"][i] + boot * m, rel=1e-12)
        assert got_soft[i].item() == pytest.approx(c["r"][i] + boot * (m - alpha * c["logp"][i]), rel=1e-12)


def test_soft_target_alpha_zero_is_clipped_double_q():
    c = _batch(4)
    args = _t(c["r"]), _t(c["q1"]), _t(c["q2"])
    a = soft_q_target(*args, _t(c["logp"]), _t(c["term"]), 0.99, 0.0)
    b = clipped_double_q_target(*args, _t(c["term"]), 0.99)
    torch.testing.assert_close(a, b)


def test_target_policy_smoothing_naive():
    rng = np.random.default_rng(5)
    a = rng.uniform(-2, 2, size=(9, 2))
    noise = rng.normal(scale=0.8, size=(9, 2))
    low, high = np.array([-2.0, -1.0]), np.array([2.0, 1.0])
    got = target_policy_smoothing(_t(a), _t(noise), 0.5, _t(low), _t(high))
    for i in range(9):
        for d in range(2):
            n = min(max(noise[i, d], -0.5), 0.5)
            want = min(max(a[i, d] + n, low[d]), high[d])
            assert got[i, d].item() == pytest.approx(want, rel=1e-12)


@pytest.mark.parametrize("kind", ["huber", "mse"])
@pytest.mark.parametrize("critics", [1, 2])
def test_q_regression_loss_naive(kind, critics):
    rng = np.random.default_rng(6)
    q = rng.normal(scale=2.0, size=(critics, 11))
    y = rng.normal(scale=2.0, size=11)
    qt = _t(q if critics > 1 else q[0]).requires_grad_()
    loss, stats = q_regression_loss(qt, _t(y), kind)
    want = 0.0
    for k in range(critics):
        tot = 0.0
        for i in range(11):
            d = q[k, i] - y[i]
            if kind == "huber":
                tot += 0.5 * d * d if abs(d) < 1 else abs(d) - 0.5
            else:
                tot += 0.5 * d * d
        want += tot / 11
    assert loss.item() == pytest.approx(want, rel=1e-12)
    assert stats["value_loss"] == pytest.approx(want, rel=1e-12)
    loss.backward()
    assert qt.grad is not None and torch.isfinite(qt.grad).all()


def test_q_regression_loss_does_not_differentiate_the_target():
    q = torch.tensor([1.0, 2.0], requires_grad=True)
    y = (q * 3).detach().requires_grad_()
    loss, _ = q_regression_loss(q, y, "mse")
    loss.backward()
    assert y.grad is None


def test_actor_losses_naive():
    c = _batch(7)
    q1, q2, logp = (_t(c[k]).requires_grad_() for k in ("q1", "q2", "logp"))
    alpha = 0.2
    loss, stats = soft_actor_loss(q1, q2, logp, alpha)
    want = sum(alpha * c["logp"][i] - min(c["q1"][i], c["q2"][i]) for i in range(13)) / 13
    assert loss.item() == pytest.approx(want, rel=1e-12)
    assert stats["entropy"] == pytest.approx(-float(np.mean(c["logp"])))
    dloss, dstats = deterministic_actor_loss(q1)
    assert dloss.item() == pytest.approx(-float(np.mean(c["q1"])), rel=1e-12)


def test_entropy_temperature_loss_naive_and_gradient_sign():
    logp = torch.tensor([-0.5, -2.0, 0.3])
    log_alpha = torch.tensor(math.log(0.4), requires_grad=True)
    loss, stats = entropy_temperature_loss(log_alpha, logp, target_entropy=-1.0)
    want = sum(-0.4 * (lp + -1.0) for lp in [-0.5, -2.0, 0.3]) / 3
    assert loss.item() == pytest.approx(want, rel=1e-6)
    assert stats["alpha"] == pytest.approx(0.4)
    loss.backward()
    # entropy -mean(logp) = 0.733 is above the target -1: the temperature must fall (gradient > 0) ...
    assert log_alpha.grad.item() > 0
    # ... and rise when the entropy is below the target
    log_alpha.grad = None
    entropy_temperature_loss(log_alpha, logp, target_entropy=2.0)[0].backward()
    assert log_alpha.grad.item() < 0


@pytest.mark.parametrize("tau", [0.0, 0.005, 0.5, 1.0])
def test_polyak_update_naive(tau):
    g = torch.Generator().manual_seed(0)
    online = [torch.randn(3, 4, generator=g), torch.randn(5, generator=g)]
    target = [torch.randn(3, 4, generator=g), torch.randn(5, generator=g)]
    want = [[(1 - tau) * float(t) + tau * float(o) for t, o in zip(tt.flatten(), oo.flatten())]
            for tt, oo in zip(target, online)]
    before_online = [o.clone() for o in online]
    polyak_update(target, online, tau)
    for got, w in zip(target, want):
        np.testing.assert_allclose(got.flatten().numpy(), w, rtol=1e-5, atol=1e-7)
    for o, b in zip(online, before_online):
        assert torch.equal(o, b)


def test_polyak_update_length_mismatch():
    with pytest.raises(ValueError):
        polyak_update([torch.zeros(1)], [], 0.5)


def test_linear_schedule():
    assert linear_schedule(1.0, 0.05, 100, 0) == 1.0
    assert linear_schedule(1.0, 0.05, 100, 50) == pytest.approx(0.525)
    assert linear_schedule(1.0, 0.05, 100, 100) == 0.05
    assert linear_schedule(1.0, 0.05, 100, 10**6) == 0.05
    assert linear_schedule(1.0, 0.05, 0, 0) == 0.05


def test_offpolicy_and_trust_region_modules_import_torch_only():
    import json
    import subprocess
    import sys
    from pathlib import Path

    code = "import rl_core.offpolicy, rl_core.trust_region, sys, json; print(json.dumps(sorted(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], cwd=Path(__file__).resolve().parents[2], capture_output=True,
                         text=True, check=True)
    mods = set(json.loads(out.stdout.strip().splitlines()[-1]))
    assert not {"gymnasium", "transformers", "rlhf", "rl_core.control", "rl_core.infra"} & mods
