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


# ------------------------------------------------------------------------------------ GRPO aggregation
from rl_core.losses import GRPO_LOSS_TYPES, aggregate_token_loss, grpo_loss  # noqa: E402


def _naive_aggregate(x, mask, kind, max_len=None, num_items=None):
    B, T = len(x), len(x[0])
    rows = [[x[b][t] for t in range(T) if mask[b][t]] for b in range(B)]
    every = [v for row in rows for v in row]
    if kind == "grpo":
        return sum(sum(r) / max(len(r), 1) for r in rows) / B
    if kind == "bnpo" or (kind == "dapo" and num_items is None):
        return sum(every) / max(len(every), 1)
    if kind == "dapo":
        return sum(every) / max(num_items, 1)
    return sum(every) / (B * max_len)


def _grpo_case(seed):
    rng = np.random.default_rng(seed)
    B, T = 4, 9
    lp = rng.normal(size=(B, T)) * 0.5 - 1.5
    old = lp + rng.normal(size=(B, T)) * 0.3
    ref = lp + rng.normal(size=(B, T)) * 0.4
    adv = rng.normal(size=(B, 1))
    mask = np.ones((B, T))
    mask[0, 3:] = 0  # a short response
    mask[1, :] = 0  # an empty one (contributes 0 to every aggregation, no nan)
    mask[2, 7:] = 0
    return lp, old, ref, adv, mask


@pytest.mark.parametrize("kind", GRPO_LOSS_TYPES)
@pytest.mark.parametrize("num_items", [None, 40.0])
def test_aggregate_token_loss_matches_loop(kind, num_items):
    rng = np.random.default_rng(1)
    x = rng.normal(size=(4, 9))
    _, _, _, _, mask = _grpo_case(0)
    got = aggregate_token_loss(torch.tensor(x), torch.tensor(mask), kind, max_completion_length=12,
                               num_items=num_items)
    want = _naive_aggregate(x.tolist(), mask.tolist(), kind, 12, num_items)
    assert got.item() == pytest.approx(want, rel=1e-12)


def test_aggregations_differ_by_length_weighting():
    """grpo weighs each SEQUENCE equally; bnpo/dapo each TOKEN; dr_grpo divides by a constant."""
    x = torch.tensor([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]])
    x[1] = 3.0
    mask = torch.tensor([[1, 0, 0, 0], [1, 1, 1, 1]])
    assert aggregate_token_loss(x, mask, "grpo").item() == pytest.approx((1.0 + 3.0) / 2)
    assert aggregate_token_loss(x, mask, "bnpo").item() == pytest.approx(13.0 / 5)
    assert aggregate_token_loss(x, mask, "dr_grpo", max_completion_length=8).item() == pytest.approx(13.0 / 16)
    with pytest.raises(ValueError, match="max_completion_length"):
        aggregate_token_loss(x, mask, "dr_grpo")
    with pytest.raises(ValueError, match="loss_type"):
        aggregate_token_loss(x, mask, "luspo")


def _naive_grpo_tokens(lp, old, ref, adv, mask, eps_lo, eps_hi, kl_coef, is_corr):
    out = []
    for b in range(len(lp)):
        row = []
        for t in range(len(lp[b])):
            r = math.exp(lp[b][t] - old[b][t])
            a = adv[b][0]
            surr = -min(r * a, min(max(r, 1 - eps_lo), 1 + eps_hi) * a)
            logr = ref[b][t] - lp[b][t]
            k3 = math.exp(logr) - 1 - logr
            row.append(surr + kl_coef * (k3 * r if is_corr else k3))
        out.append(row)
    return out


@pytest.mark.parametrize("kind", GRPO_LOSS_TYPES)
@pytest.mark.parametrize("kl_coef,is_corr", [(0.0, True), (0.04, True), (0.04, False)])
@pytest.mark.parametrize("eps_hi", [None, 0.28])
def test_grpo_loss_matches_loop(kind, kl_coef, is_corr, eps_hi):
    lp, old, ref, adv, mask = _grpo_case(2)
    tokens = _naive_grpo_tokens(lp.tolist(), old.tolist(), ref.tolist(), adv.tolist(), mask.tolist(), 0.2,
                                eps_hi or 0.2, kl_coef, is_corr)
    want = _naive_aggregate(tokens, mask.tolist(), kind, 16)
    lpt = torch.tensor(lp, requires_grad=True)
    loss, stats = grpo_loss(lpt, torch.tensor(old), torch.tensor(adv), torch.tensor(mask), loss_type=kind,
                            clip_eps=0.2, clip_eps_high=eps_hi, ref_logprobs=torch.tensor(ref), kl_coef=kl_coef,
                            kl_importance_correction=is_corr, max_completion_length=16)
    assert loss.item() == pytest.approx(want, rel=1e-10)
    assert ("kl" in stats) == (kl_coef != 0)
    # gradient by central differences on the naive loop, at a few real tokens
    loss.backward()
    for b, t in [(0, 0), (2, 5), (3, 8)]:
        h = 1e-6
        up, dn = lp.copy(), lp.copy()
        up[b, t] += h
        dn[b, t] -= h
        f = [_naive_aggregate(_naive_grpo_tokens(z.tolist(), old.tolist(), ref.tolist(), adv.tolist(),
                                                 mask.tolist(), 0.2, eps_hi or 0.2, kl_coef, is_corr),
                              mask.tolist(), kind, 16) for z in (up, dn)]
        assert lpt.grad[b, t].item() == pytest.approx((f[0] - f[1]) / (2 * h), rel=1e-5, abs=1e-9)
    assert lpt.grad[1].abs().sum() == 0  # the empty response gets no gradient


def test_grpo_loss_on_policy_is_minus_mean_advantage_and_clip_stats():
    lp = torch.full((2, 3), -1.0)
    adv = torch.tensor([[1.0], [-2.0]])
    loss, stats = grpo_loss(lp, lp, adv, loss_type="bnpo")
    assert loss.item() == pytest.approx(0.5)
    assert stats["clip_ratio/region_mean"] == 0.0
    # ratio 1.5 on row 0 (A > 0): above 1 + 0.28, high-clipped; row 1 (A < 0) ratio 0.5: low-clipped
    new = torch.tensor([[math.log(1.5) - 1.0] * 3, [math.log(0.5) - 1.0] * 3])
    _, stats = grpo_loss(new, lp, adv, loss_type="bnpo", clip_eps=0.2, clip_eps_high=0.28)
    assert stats["clip_ratio/high_mean"] == 0.5 and stats["clip_ratio/low_mean"] == 0.5
    assert stats["clip_ratio/region_mean"] == 1.0
    with pytest.raises(ValueError, match="ref_logprobs"):
        grpo_loss(lp, lp, adv, kl_coef=0.1)
