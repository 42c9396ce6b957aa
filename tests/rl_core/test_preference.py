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


# --------------------------------------------------------------------- CPO / SimPO / ORPO / KTO, naive loops
from rl_core.preference import CPO_KINDS, cpo_loss, kto_loss, orpo_loss, simpo_loss  # noqa: E402


def _lsig(x):
    return -math.log1p(math.exp(-x)) if x >= 0 else x - math.log1p(math.exp(x))


def _pairs(n, seed):
    rng = np.random.default_rng(seed)
    nc = [int(k) for k in rng.integers(1, 15, size=n)]
    nr = [int(k) for k in rng.integers(1, 15, size=n)]
    # summed log-probs: about -1.5 nats per token, so the averages lie in (-inf, 0) as real ones do
    pc = [-abs(v) for v in rng.normal(1.5, 0.8, size=n) * np.array(nc)]
    pr = [-abs(v) for v in rng.normal(1.8, 0.8, size=n) * np.array(nr)]
    return pc, pr, nc, nr


def _t64(x):
    return torch.tensor(x, dtype=torch.float64)


def naive_cpo(pc, pr, nc, nr, beta, kind, eps, gamma, nll_coef):
    n = len(pc)
    losses, lcs, lrs = [], [], []
    for i in range(n):
        lc, lr = (pc[i] / nc[i], pr[i] / nr[i]) if kind in ("ipo", "simpo") else (pc[i], pr[i])
        d = lc - lr
        if kind == "sigmoid":
            losses.append(-(1 - eps) * _lsig(beta * d) - eps * _lsig(-beta * d))
        elif kind == "simpo":
            z = beta * d - gamma
            losses.append(-(1 - eps) * _lsig(z) - eps * _lsig(-z))
        elif kind == "hinge":
            losses.append(max(0.0, 1 - beta * d))
        else:
            losses.append((d - 1 / (2 * beta)) ** 2)
        lcs.append(lc)
        lrs.append(lr)
    nll = -sum(pc) / sum(nc)
    return sum(losses) / n + nll_coef * nll, nll, lcs, lrs


@pytest.mark.parametrize("kind", CPO_KINDS)
@pytest.mark.parametrize("beta", [0.1, 2.0])
@pytest.mark.parametrize("nll_coef", [0.0, 1.0])
def test_cpo_kinds_match_naive(kind, beta, nll_coef):
    pc, pr, nc, nr = _pairs(7, seed=1)
    eps = 0.1 if kind in ("sigmoid", "simpo") else 0.0
    loss, stats = cpo_loss(_t64(pc), _t64(pr), beta, kind, eps, chosen_lengths=_t64(nc),
                           rejected_lengths=_t64(nr), gamma=0.7, nll_coef=nll_coef)
    want, nll, lcs, lrs = naive_cpo(pc, pr, nc, nr, beta, kind, eps, 0.7, nll_coef)
    assert loss.item() == pytest.approx(want, rel=1e-10)
    assert stats["loss"] == pytest.approx(want, rel=1e-10)
    assert stats["rewards/chosen"] == pytest.approx(beta * sum(lcs) / 7, rel=1e-10)
    assert stats["rewards/accuracies"] == pytest.approx(sum(c > r for c, r in zip(lcs, lrs)) / 7)
    assert stats["logps/rejected"] == pytest.approx(sum(lrs) / 7, rel=1e-10)
    assert stats["nll_loss"] == (pytest.approx(nll, rel=1e-10) if nll_coef else 0.0)


def test_simpo_is_cpo_simpo_without_nll_and_gradient():
    pc, pr, nc, nr = _pairs(5, seed=2)
    a, b = _t64(pc).requires_grad_(), _t64(pr).requires_grad_()
    loss, _ = simpo_loss(a, b, _t64(nc), _t64(nr), beta=2.0, gamma=0.5)
    want, _, _, _ = naive_cpo(pc, pr, nc, nr, 2.0, "simpo", 0.0, 0.5, 0.0)
    assert loss.item() == pytest.approx(want, rel=1e-12)
    loss.backward()
    # d/d pc_i of mean(-log sigmoid(beta (pc/nc - pr/nr) - gamma)) = -beta / nc_i * sigmoid(-z_i) / B
    for i in range(5):
        z = 2.0 * (pc[i] / nc[i] - pr[i] / nr[i]) - 0.5
        g = -2.0 / nc[i] / (1 + math.exp(z)) / 5
        assert a.grad[i].item() == pytest.approx(g, rel=1e-10)
        assert b.grad[i].item() == pytest.approx(-g * nc[i] / nr[i], rel=1e-10)


def test_simpo_length_normalisation_matters():
    """Doubling a response (same per-token log-prob, twice the tokens) leaves SimPO unchanged; CPO moves."""
    pc, pr, nc, nr = _t64([-6.0]), _t64([-9.0]), _t64([3.0]), _t64([3.0])
    base = simpo_loss(pc, pr, nc, nr)[0].item()
    assert simpo_loss(2 * pc, pr, 2 * nc, nr)[0].item() == pytest.approx(base, rel=1e-14)
    assert cpo_loss(2 * pc, pr, 0.5, nll_coef=0.0)[0].item() != pytest.approx(
        cpo_loss(pc, pr, 0.5, nll_coef=0.0)[0].item())


def naive_orpo(pc, pr, nc, nr, lam):
    ors, lo = [], []
    for i in range(len(pc)):
        ac, ar = pc[i] / nc[i], pr[i] / nr[i]
        log_odds = (ac - ar) - (math.log(1 - math.exp(ac)) - math.log(1 - math.exp(ar)))
        lo.append(log_odds)
        ors.append(_lsig(log_odds))
    nll = -sum(pc) / sum(nc)
    return nll - lam * sum(ors) / len(pc), nll, sum(ors) / len(pc), sum(lo) / len(pc)


@pytest.mark.parametrize("lam", [0.0, 0.1, 1.0])
@pytest.mark.parametrize("seed", [0, 3])
def test_orpo_matches_naive(lam, seed):
    pc, pr, nc, nr = _pairs(6, seed)
    nc[0], pc[0] = 1, -0.2  # a short likely response: a = -0.2 > -ln 2, the other log1mexp branch
    loss, stats = orpo_loss(_t64(pc), _t64(pr), _t64(nc), _t64(nr), lam)
    want, nll, ratio, log_odds = naive_orpo(pc, pr, nc, nr, lam)
    assert loss.item() == pytest.approx(want, rel=1e-10)
    assert stats["nll_loss"] == pytest.approx(nll, rel=1e-10)
    assert stats["log_odds_ratio"] == pytest.approx(ratio, rel=1e-10)
    assert stats["log_odds_chosen"] == pytest.approx(log_odds, rel=1e-10)
    # an explicit NLL replaces the default one
    loss2, _ = orpo_loss(_t64(pc), _t64(pr), _t64(nc), _t64(nr), lam, chosen_nll=torch.tensor(3.0, dtype=torch.float64))
    assert loss2.item() == pytest.approx(want - nll + 3.0, rel=1e-10)


def test_orpo_gradient_by_finite_differences():
    pc, pr, nc, nr = _pairs(4, seed=5)
    a = _t64(pc).requires_grad_()
    orpo_loss(a, _t64(pr), _t64(nc), _t64(nr), 0.5)[0].backward()
    for i in range(4):
        h = 1e-6
        up, dn = list(pc), list(pc)
        up[i] += h
        dn[i] -= h
        fd = (naive_orpo(up, pr, nc, nr, 0.5)[0] - naive_orpo(dn, pr, nc, nr, 0.5)[0]) / (2 * h)
        assert a.grad[i].item() == pytest.approx(fd, rel=1e-6)


def naive_kto(p, r, y, pk, rk, beta, wd, wu, kind):
    sig = lambda x: 1 / (1 + math.exp(-x))  # noqa: E731
    z0 = max(0.0, sum(a - b for a, b in zip(pk, rk)) / len(pk)) if pk is not None else 0.0
    losses = []
    for pi, ri, yi in zip(p, r, y):
        h = pi - ri
        if kind == "kto":
            losses.append(wd * (1 - sig(beta * (h - z0))) if yi else wu * (1 - sig(beta * (z0 - h))))
        else:
            losses.append(wd * (1 - sig(beta * h)) if yi else wu * sig(beta * h))
    good = [beta * (a - b) for a, b, c in zip(p, r, y) if c]
    bad = [beta * (a - b) for a, b, c in zip(p, r, y) if not c]
    return sum(losses) / len(losses), z0, sum(good) / max(len(good), 1), sum(bad) / max(len(bad), 1)


@pytest.mark.parametrize("kind", ["kto", "apo_zero_unpaired"])
@pytest.mark.parametrize("weights", [(1.0, 1.0), (1.0, 1.33), (0.7, 1.0)])
@pytest.mark.parametrize("with_kl", [True, False])
def test_kto_matches_naive(kind, weights, with_kl):
    rng = np.random.default_rng(4)
    n = 9
    p = list(rng.normal(-20, 5, size=n))
    r = [v + d for v, d in zip(p, rng.normal(0, 3, size=n))]
    y = [bool(v) for v in rng.integers(0, 2, size=n)]
    pk = list(rng.normal(-25, 5, size=n))
    rk = [v - abs(d) for v, d in zip(pk, rng.normal(0, 2, size=n))]  # policy above ref: z0 > 0
    kl = {"policy_kl_logps": _t64(pk), "ref_kl_logps": _t64(rk)} if with_kl else {}
    loss, stats = kto_loss(_t64(p), _t64(r), torch.tensor(y), 0.3, desirable_weight=weights[0],
                           undesirable_weight=weights[1], kind=kind, **kl)
    want, z0, rc, rr = naive_kto(p, r, y, pk if with_kl else None, rk, 0.3, *weights, kind)
    assert loss.item() == pytest.approx(want, rel=1e-10)
    assert stats["kl"] == pytest.approx(z0, rel=1e-10, abs=1e-15)
    assert (stats["kl"] > 0) == with_kl
    assert stats["rewards/chosen"] == pytest.approx(rc, rel=1e-10)
    assert stats["rewards/rejected"] == pytest.approx(rr, rel=1e-10)
    assert stats["n_desirable"] == sum(y)


def test_kto_reference_point_clamped_and_detached():
    p = _t64([-3.0, -4.0]).requires_grad_()
    pk = _t64([-10.0, -10.0]).requires_grad_()
    rk = _t64([-8.0, -8.0])  # policy BELOW ref on mismatched pairs: z0 = max(0, -2) = 0
    loss, stats = kto_loss(p, _t64([-3.0, -4.0]), torch.tensor([1, 0]), 0.5, policy_kl_logps=pk, ref_kl_logps=rk)
    assert stats["kl"] == 0.0
    assert loss.item() == pytest.approx(0.5)  # at r = z0 = 0 each loss is 1 - sigmoid(0)
    loss.backward()
    assert pk.grad is None  # z0 is a constant of the loss
    # one-sided batches: the absent side reports 0, margins 0
    _, s = kto_loss(_t64([-1.0]), _t64([-2.0]), torch.tensor([True]), 0.1)
    assert s["rewards/rejected"] == 0.0 and s["rewards/margins"] == 0.0 and s["n_undesirable"] == 0.0


def test_new_losses_argument_checks():
    z = torch.zeros(3)
    with pytest.raises(ValueError, match="kind"):
        cpo_loss(z, z, 0.1, "robust")
    with pytest.raises(ValueError, match="length"):
        cpo_loss(z, z, 0.1, "simpo")
    with pytest.raises(ValueError, match="label_smoothing"):
        cpo_loss(z, z, 0.1, "hinge", 0.1, nll_coef=0.0)
    with pytest.raises(ValueError, match="nll"):
        cpo_loss(z, z, 0.1, "sigmoid")  # nll_coef=1 needs lengths or an explicit NLL
    with pytest.raises(ValueError, match="length"):
        orpo_loss(z, z, None, None)
    with pytest.raises(ValueError, match="labels"):
        kto_loss(z, z, torch.zeros(4), 0.1)
    with pytest.raises(ValueError, match="both"):
        kto_loss(z, z, torch.zeros(3), 0.1, policy_kl_logps=z)
    with pytest.raises(ValueError, match="kind"):
        kto_loss(z, z, torch.zeros(3), 0.1, kind="bco")
