"""Tier (a) tests of rl_core.preference.dpo_loss: every kind against naive python math on made-up
log-probs, the ln 2 identity, gradients, and argument checks."""

import math

import numpy as np
import pytest
import torch

from rl_core.preference import DPO_KINDS, dpo_loss

STAT_NAMES = {"loss", "rewards/chosen", "rewards/rejected", "rewards/margins", "rewards/accuracies",
              "logps/chosen", "logps/rejected"}


def _logsig(x):
    # log sigmoid(x), naive but stable for the magnitudes used here
    return -math.log1p(math.exp(-x)) if x >= 0 else x - math.log1p(math.exp(x))


def naive_dpo(pc, pr, rc, rr, beta, kind, eps=0.0, nc=None, nr=None):
    """Per-pair loss written out from the papers / TRL 1.20's formulas, one pair at a time."""
    losses, rew_c, rew_r = [], [], []
    for i in range(len(pc)):
        h = (pc[i] - rc[i]) - (pr[i] - rr[i])
        if kind == "sigmoid":
            losses.append(-_logsig(beta * h))
        elif kind == "cdpo":
            losses.append(-(1 - eps) * _logsig(beta * h) - eps * _logsig(-beta * h))
        elif kind == "hinge":
            losses.append(max(0.0, 1 - beta * h))
        elif kind == "ipo":
            lc = max(nc[i], 1) if nc is not None else 1
            lr = max(nr[i], 1) if nr is not None else 1
            h_avg = (pc[i] - rc[i]) / lc - (pr[i] - rr[i]) / lr
            losses.append((h_avg - 1 / (2 * beta)) ** 2)
        rew_c.append(beta * (pc[i] - rc[i]))
        rew_r.append(beta * (pr[i] - rr[i]))
    n = len(pc)
    return {
        "loss": sum(losses) / n,
        "rewards/chosen": sum(rew_c) / n,
        "rewards/rejected": sum(rew_r) / n,
        "rewards/margins": sum(c - r for c, r in zip(rew_c, rew_r)) / n,
        "rewards/accuracies": sum(1.0 for c, r in zip(rew_c, rew_r) if c > r) / n,
        "logps/chosen": sum(pc) / n,
        "logps/rejected": sum(pr) / n,
    }


def _case(n=6, seed=0):
    rng = np.random.default_rng(seed)
    pc = list(rng.normal(-12.0, 4.0, size=n))
    pr = list(rng.normal(-14.0, 4.0, size=n))
    rc = [v + d for v, d in zip(pc, rng.normal(0.0, 2.0, size=n))]
    rr = [v + d for v, d in zip(pr, rng.normal(0.0, 2.0, size=n))]
    nc = [int(k) for k in rng.integers(1, 12, size=n)]
    nr = [int(k) for k in rng.integers(1, 12, size=n)]
    nc[0] = 0  # a zero length is clamped to 1, as in TRL
    return pc, pr, rc, rr, nc, nr


def _t(x):
    return torch.tensor(x, dtype=torch.float64)


@pytest.mark.parametrize("beta", [0.05, 0.1, 0.5, 2.0])
@pytest.mark.parametrize("kind,eps", [("sigmoid", 0.0), ("cdpo", 0.0), ("cdpo", 0.1), ("cdpo", 0.3),
                                      ("hinge", 0.0), ("ipo", 0.0)])
@pytest.mark.parametrize("seed", [0, 1])
def test_each_kind_matches_hand_computation(kind, eps, beta, seed):
    pc, pr, rc, rr, nc, nr = _case(seed=seed)
    lengths = {"chosen_lengths": _t(nc), "rejected_lengths": _t(nr)} if kind == "ipo" else {}
    loss, stats = dpo_loss(_t(pc), _t(pr), _t(rc), _t(rr), beta, kind, eps, **lengths)
    want = naive_dpo(pc, pr, rc, rr, beta, kind, eps, nc if kind == "ipo" else None, nr if kind == "ipo" else None)
    assert loss.item() == pytest.approx(want["loss"], rel=1e-10, abs=1e-12)
    assert set(stats) == STAT_NAMES
    for k, v in want.items():
        assert stats[k] == pytest.approx(v, rel=1e-10, abs=1e-12), k
        assert isinstance(stats[k], float)


def test_ipo_without_lengths_uses_sums():
    pc, pr, rc, rr, _, _ = _case()
    loss, _ = dpo_loss(_t(pc), _t(pr), _t(rc), _t(rr), 0.1, "ipo")
    assert loss.item() == pytest.approx(naive_dpo(pc, pr, rc, rr, 0.1, "ipo")["loss"], rel=1e-12)


def test_hand_values_on_one_pair():
    # h = (-5 - -6) - (-9 - -8) = 1 - (-1) = 2
    args = (_t([-5.0]), _t([-9.0]), _t([-6.0]), _t([-8.0]))
    beta = 0.5
    assert dpo_loss(*args, beta, "sigmoid")[0].item() == pytest.approx(math.log(1 + math.exp(-1.0)))
    assert dpo_loss(*args, beta, "hinge")[0].item() == pytest.approx(0.0)
    assert dpo_loss(*args, 0.25, "hinge")[0].item() == pytest.approx(0.5)
    assert dpo_loss(*args, beta, "ipo")[0].item() == pytest.approx((2.0 - 1.0) ** 2)
    assert dpo_loss(*args, beta, "cdpo", 0.2)[0].item() == pytest.approx(
        0.8 * math.log(1 + math.exp(-1.0)) + 0.2 * math.log(1 + math.exp(1.0)))
    _, stats = dpo_loss(*args, beta, "sigmoid")
    assert stats["rewards/chosen"] == pytest.approx(0.5)
    assert stats["rewards/rejected"] == pytest.approx(-0.5)
    assert stats["rewards/margins"] == pytest.approx(1.0)
    assert stats["rewards/accuracies"] == 1.0


@pytest.mark.parametrize("beta", [0.01, 0.1, 1.0])
def test_policy_equals_reference_is_ln2(beta):
    pc, pr, _, _, _, _ = _case()
    loss, stats = dpo_loss(_t(pc), _t(pr), _t(pc), _t(pr), beta, "sigmoid")
    assert loss.item() == pytest.approx(math.log(2), abs=1e-12)
    assert stats["rewards/margins"] == 0.0
    assert stats["rewards/accuracies"] == 0.0  # ties count as wrong, as in TRL
    # and cdpo's loss at h = 0 is ln 2 for any eps; hinge is 1; ipo is (1 / 2 beta)^2
    assert dpo_loss(_t(pc), _t(pr), _t(pc), _t(pr), beta, "cdpo", 0.2)[0].item() == pytest.approx(math.log(2))
    assert dpo_loss(_t(pc), _t(pr), _t(pc), _t(pr), beta, "hinge")[0].item() == pytest.approx(1.0)
    assert dpo_loss(_t(pc), _t(pr), _t(pc), _t(pr), beta, "ipo")[0].item() == pytest.approx(1 / (2 * beta) ** 2)


def test_cdpo_with_zero_smoothing_is_sigmoid():
    pc, pr, rc, rr, _, _ = _case(seed=3)
    a = dpo_loss(_t(pc), _t(pr), _t(rc), _t(rr), 0.1, "sigmoid")[0]
    b = dpo_loss(_t(pc), _t(pr), _t(rc), _t(rr), 0.1, "cdpo", 0.0)[0]
    assert a.item() == pytest.approx(b.item(), rel=1e-14)


def test_sigmoid_gradient_and_reference_is_constant():
    pc, pr, rc, rr, _, _ = _case(n=4, seed=2)
    beta = 0.3
    pct, prt = _t(pc).requires_grad_(), _t(pr).requires_grad_()
    rct, rrt = _t(rc).requires_grad_(), _t(rr).requires_grad_()
    loss, _ = dpo_loss(pct, prt, rct, rrt, beta, "sigmoid")
    loss.backward()
    # d/d pc_i of mean(-log sigmoid(beta h_i)) = -beta * sigmoid(-beta h_i) / B
    for i in range(4):
        h = (pc[i] - rc[i]) - (pr[i] - rr[i])
        g = -beta / (1 + math.exp(beta * h)) / 4
        assert pct.grad[i].item() == pytest.approx(g, rel=1e-10)
        assert prt.grad[i].item() == pytest.approx(-g, rel=1e-10)
    assert rct.grad is None and rrt.grad is None  # reference log-probs are constants of the loss


def test_inputs_not_modified():
    pc, pr, rc, rr, nc, nr = _case()
    ts = [_t(pc), _t(pr), _t(rc), _t(rr)]
    copies = [t.clone() for t in ts]
    for kind in DPO_KINDS:
        extra = {"chosen_lengths": _t(nc), "rejected_lengths": _t(nr)} if kind == "ipo" else {}
        dpo_loss(*ts, 0.1, kind, **extra)
    for t, c in zip(ts, copies):
        assert torch.equal(t, c)


def test_argument_checks():
    z = torch.zeros(3)
    with pytest.raises(ValueError, match="kind"):
        dpo_loss(z, z, z, z, 0.1, "robust")
    with pytest.raises(ValueError, match="beta"):
        dpo_loss(z, z, z, z, 0.0, "sigmoid")
    with pytest.raises(ValueError, match="cdpo"):
        dpo_loss(z, z, z, z, 0.1, "sigmoid", 0.1)  # TRL 1.20's sigmoid ignores it; we refuse
    with pytest.raises(ValueError, match="label_smoothing"):
        dpo_loss(z, z, z, z, 0.1, "cdpo", 0.5)
    with pytest.raises(ValueError, match="must both be"):
        dpo_loss(z, torch.zeros(4), z, z, 0.1, "sigmoid")
    with pytest.raises(ValueError, match="must both be"):
        dpo_loss(z[:, None], z[:, None], z[:, None], z[:, None], 0.1, "sigmoid")
    with pytest.raises(ValueError, match="both"):
        dpo_loss(z, z, z, z, 0.1, "ipo", chosen_lengths=torch.ones(3))


@pytest.mark.parametrize("kind", ["sigmoid", "ipo", "hinge"])
@pytest.mark.parametrize("w", [0.5, 2.0])
def test_sft_weight_adds_the_chosen_token_mean_nll(kind, w):
    """RPO: the loss plus w times the chosen responses' NLL per token over the batch (TRL's
    loss_type ["sigmoid", "sft"], loss_weights [1, w]), and the gradient of that term reaches pi_c only."""
    pc, pr, rc, rr, nc, nr = _case(seed=3)
    lengths = {"chosen_lengths": _t(nc), "rejected_lengths": _t(nr)}
    base = naive_dpo(pc, pr, rc, rr, 0.1, kind, 0.0, nc if kind == "ipo" else None, nr if kind == "ipo" else None)
    tokens = sum(max(n, 1) for n in nc)  # an empty response counts as one token, as the length normalisers do
    nll = -sum(pc) / tokens
    pct = _t(pc).requires_grad_()
    loss, stats = dpo_loss(pct, _t(pr), _t(rc), _t(rr), 0.1, kind, **lengths, sft_weight=w)
    assert loss.item() == pytest.approx(base["loss"] + w * nll, rel=1e-10)
    assert stats["nll_loss"] == pytest.approx(nll, rel=1e-10)
    loss.backward()
    plain = _t(pc).requires_grad_()
    dpo_loss(plain, _t(pr), _t(rc), _t(rr), 0.1, kind, **lengths)[0].backward()
    # d(w * nll)/d pc_i = -w / tokens, the same for every pair
    assert torch.allclose(pct.grad - plain.grad, torch.full((len(pc),), -w / tokens, dtype=torch.float64))


def test_sft_weight_checks():
    z = torch.zeros(2)
    with pytest.raises(ValueError, match="chosen_lengths"):
        dpo_loss(z, z, z, z, 0.1, "sigmoid", sft_weight=1.0)
    with pytest.raises(ValueError, match="sft_weight"):
        dpo_loss(z, z, z, z, 0.1, "sigmoid", chosen_lengths=z + 1, rejected_lengths=z + 1, sft_weight=-1.0)
    _, stats = dpo_loss(z, z, z, z, 0.1, "sigmoid")
    assert "nll_loss" not in stats  # only reported when the term is on
