"""Tier (a) tests of rl_core.losses against naive loops, plus the PPO identities and gradients."""

import math

import numpy as np
import pytest
import torch

from rl_core.losses import (
    entropy_loss,
    policy_gradient_loss,
    ppo_clip_loss,
    ppo_kl_penalty_loss,
    value_loss,
)

SHAPES = [(7,), (3, 11), (5, 1)]


def _case(shape, seed=0, with_mask=True):
    rng = np.random.default_rng(seed)
    lp = rng.normal(size=shape) * 0.5 - 1.0
    old = lp + rng.normal(size=shape) * 0.3
    adv = rng.normal(size=shape)
    mask = (rng.random(shape) < 0.75).astype(float) if with_mask else np.ones(shape)
    mask.reshape(-1)[0] = 1.0
    return lp, old, adv, mask


def _flat(*arrays):
    return [[float(v) for v in np.asarray(a).reshape(-1)] for a in arrays]


def _mmean(vals, ms):
    n = sum(1 for m in ms if m)
    return sum(v for v, m in zip(vals, ms) if m) / max(n, 1)


@pytest.mark.parametrize("shape", SHAPES)
def test_policy_gradient_loss_and_grad(shape):
    lp, _, adv, mask = _case(shape)
    lpt = torch.tensor(lp, requires_grad=True)
    loss, stats = policy_gradient_loss(lpt, torch.tensor(adv), torch.tensor(mask))
    lps, advs, ms = _flat(lp, adv, mask)
    want = -_mmean([a * b for a, b in zip(lps, advs)], ms)
    assert loss.item() == pytest.approx(want, abs=1e-12)
    assert stats == {"policy_loss": pytest.approx(want, abs=1e-12)}
    loss.backward()
    n = sum(ms)
    np.testing.assert_allclose(lpt.grad.reshape(-1).numpy(), [-a * m / n for a, m in zip(advs, ms)], atol=1e-12)


def naive_clip(lp, old, adv, mask, eps):
    losses, kls, clips, ratios = [], [], [], []
    for a, b, A in zip(lp, old, adv):
        r = math.exp(a - b)
        losses.append(max(-A * r, -A * min(max(r, 1 - eps), 1 + eps)))
        kls.append((r - 1) - (a - b))
        clips.append(1.0 if abs(r - 1) > eps else 0.0)
        ratios.append(r)
    return {
        "policy_loss": _mmean(losses, mask),
        "approx_kl": _mmean(kls, mask),
        "clipfrac": _mmean(clips, mask),
        "ratio": _mmean(ratios, mask),
    }


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("clip_eps", [0.1, 0.2])
@pytest.mark.parametrize("with_mask", [True, False])
def test_ppo_clip_loss_matches_loop(shape, clip_eps, with_mask):
    lp, old, adv, mask = _case(shape, 1, with_mask)
    inputs = [torch.tensor(x) for x in (lp, old, adv)]
    copies = [x.clone() for x in inputs]
    loss, stats = ppo_clip_loss(*inputs, clip_eps, torch.tensor(mask) if with_mask else None)
    want = naive_clip(*_flat(lp, old, adv, mask), clip_eps)
    assert loss.item() == pytest.approx(want["policy_loss"], abs=1e-12)
    assert set(stats) == set(want)
    for k in want:
        assert isinstance(stats[k], float) and stats[k] == pytest.approx(want[k], abs=1e-12), k
    for x, c in zip(inputs, copies):
        assert torch.equal(x, c)


@pytest.mark.parametrize("shape", SHAPES)
def test_ppo_at_ratio_one_is_minus_mean_advantage(shape):
    lp, _, adv, mask = _case(shape, 2)
    lpt, advt, mt = torch.tensor(lp), torch.tensor(adv), torch.tensor(mask)
    want = -_mmean(*_flat(adv, mask))
    loss, stats = ppo_clip_loss(lpt, lpt.clone(), advt, 0.2, mt)
    assert loss.item() == pytest.approx(want, abs=1e-12)
    assert stats["approx_kl"] == 0.0 and stats["clipfrac"] == 0.0 and stats["ratio"] == pytest.approx(1.0)
    loss_kl, stats_kl = ppo_kl_penalty_loss(lpt, lpt.clone(), advt, 0.5, mt)
    assert loss_kl.item() == pytest.approx(want, abs=1e-12)
    assert stats_kl["approx_kl"] == 0.0
    # and the PPO gradient at ratio 1 is the vanilla policy gradient
    a = torch.tensor(lp, requires_grad=True)
    b = torch.tensor(lp, requires_grad=True)
    ppo_clip_loss(a, a.detach(), advt, 0.2, mt)[0].backward()
    policy_gradient_loss(b, advt, mt)[0].backward()
    torch.testing.assert_close(a.grad, b.grad)


def test_clipped_side_has_zero_gradient():
    eps = 0.2
    old = torch.zeros(6, dtype=torch.float64)
    # ratios: above / inside / below the clip range, for A > 0 and A < 0
    r = torch.tensor([1.5, 1.05, 0.5, 1.5, 1.05, 0.5], dtype=torch.float64)
    adv = torch.tensor([1.0, 1.0, 1.0, -1.0, -1.0, -1.0], dtype=torch.float64)
    lp = r.log().requires_grad_(True)
    loss, stats = ppo_clip_loss(lp, old, adv, eps)
    loss.backward()
    g = lp.grad.tolist()
    # d/dlp of -A * r / n = -A * r / n where unclipped is active
    n = 6
    assert g[0] == 0.0  # A>0, r>1+eps: clipped, no push further up
    assert g[1] == pytest.approx(-1.05 / n)
    assert g[2] == pytest.approx(-0.5 / n)  # A>0, r<1-eps: unclipped (min picks r*A), still pushed up
    assert g[3] == pytest.approx(1.5 / n)  # A<0, r>1+eps: unclipped, pushed down
    assert g[4] == pytest.approx(1.05 / n)
    assert g[5] == 0.0  # A<0, r<1-eps: clipped
    assert stats["clipfrac"] == pytest.approx(4 / 6)


def test_losses_treat_data_as_constants():
    lp = torch.zeros(4, requires_grad=True)
    adv = torch.ones(4, requires_grad=True)
    old = torch.zeros(4, requires_grad=True)
    (ppo_clip_loss(lp, old, adv, 0.2)[0] + policy_gradient_loss(lp, adv)[0]).backward()
    assert adv.grad is None and old.grad is None and lp.grad is not None


def test_shape_guard_rejects_unaligned_per_row_tensors():
    lp = torch.zeros(4, 4)
    with pytest.raises(ValueError):
        ppo_clip_loss(lp, lp, torch.zeros(4), 0.2)
    with pytest.raises(ValueError):
        policy_gradient_loss(lp, torch.zeros(4, 4), torch.ones(4))
    loss, _ = ppo_clip_loss(lp, lp, torch.ones(4, 1), 0.2)  # [B, 1] broadcasts along time
    assert loss.item() == -1.0


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("kl_coef", [0.0, 0.3])
def test_ppo_kl_penalty_matches_loop(shape, kl_coef):
    lp, old, adv, mask = _case(shape, 3)
    lpt = torch.tensor(lp, requires_grad=True)
    loss, stats = ppo_kl_penalty_loss(lpt, torch.tensor(old), torch.tensor(adv), kl_coef, torch.tensor(mask))
    lps, olds, advs, ms = _flat(lp, old, adv, mask)
    terms, kls, ratios = [], [], []
    for a, b, A in zip(lps, olds, advs):
        r = math.exp(a - b)
        kl = (r - 1) - math.log(r)  # k3 of KL(pi_old || pi) for samples from pi_old
        terms.append(r * A - kl_coef * kl)
        kls.append(kl)
        ratios.append(r)
    assert loss.item() == pytest.approx(-_mmean(terms, ms), abs=1e-12)
    assert set(stats) == {"policy_loss", "approx_kl", "ratio"}
    assert stats["approx_kl"] == pytest.approx(_mmean(kls, ms), abs=1e-12)
    assert stats["ratio"] == pytest.approx(_mmean(ratios, ms), abs=1e-12)
    # gradient: d/dlp of -(r A - c((r-1) - log r)) / n = -(r A - c (r - 1)) / n
    loss.backward()
    n = sum(ms)
    want_g = [-(math.exp(a - b) * A - kl_coef * (math.exp(a - b) - 1)) * m / n for a, b, A, m in zip(lps, olds, advs, ms)]
    np.testing.assert_allclose(lpt.grad.reshape(-1).numpy(), want_g, atol=1e-12)


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("value_clip_eps", [None, 0.1, 0.5])
def test_value_loss_matches_loop(shape, value_clip_eps):
    rng = np.random.default_rng(4)
    v, old, ret = rng.normal(size=shape), rng.normal(size=shape), rng.normal(size=shape)
    mask = (rng.random(shape) < 0.75).astype(float)
    mask.reshape(-1)[0] = 1
    vt = torch.tensor(v, requires_grad=True)
    loss, stats = value_loss(vt, torch.tensor(ret), torch.tensor(old), value_clip_eps, torch.tensor(mask))
    vs, olds, rets, ms = _flat(v, old, ret, mask)
    losses, clipped = [], []
    for a, o, R in zip(vs, olds, rets):
        l1 = (a - R) ** 2
        if value_clip_eps is None:
            losses.append(l1)
            continue
        vc = o + min(max(a - o, -value_clip_eps), value_clip_eps)
        l2 = (vc - R) ** 2
        losses.append(max(l1, l2))
        clipped.append(1.0 if l2 > l1 else 0.0)
    assert loss.item() == pytest.approx(0.5 * _mmean(losses, ms), abs=1e-12)
    assert stats["value_loss"] == pytest.approx(0.5 * _mmean(losses, ms), abs=1e-12)
    if value_clip_eps is None:
        assert set(stats) == {"value_loss"}
    else:
        assert stats["value_clipfrac"] == pytest.approx(_mmean(clipped, ms), abs=1e-12)
    loss.backward()
    assert torch.isfinite(vt.grad).all()


def test_value_clipping_gradient():
    old = torch.zeros(2, dtype=torch.float64)
    ret = torch.tensor([1.0, 1.0], dtype=torch.float64)
    # element 0 moved past the clip towards the target: clipped term (larger error) is active -> no grad
    # element 1 moved past the clip away from the target: unclipped term is larger -> gradient flows
    v = torch.tensor([0.8, -0.8], dtype=torch.float64, requires_grad=True)
    loss, stats = value_loss(v, ret, old, 0.2)
    loss.backward()
    assert v.grad[0] == 0.0
    assert v.grad[1] == pytest.approx(0.5 * 2 * (-0.8 - 1.0) / 2)
    assert stats["value_clipfrac"] == 0.5
    assert loss.item() == pytest.approx(0.5 * ((0.2 - 1) ** 2 + (-0.8 - 1) ** 2) / 2)
    with pytest.raises(ValueError):
        value_loss(v, ret, None, 0.2)


def test_entropy_loss():
    ent = torch.tensor([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    mask = torch.tensor([[1, 1, 0], [1, 0, 0]])
    loss, stats = entropy_loss(ent, mask)
    assert loss.item() == pytest.approx(-7.0 / 3)
    assert stats == {"entropy": pytest.approx(7.0 / 3)}
    assert entropy_loss(ent)[0].item() == pytest.approx(-3.5)
