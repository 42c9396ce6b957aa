"""rl_core.offline against naive loops written here, plus the identities that pin each loss down."""

from __future__ import annotations

import math

import pytest
import torch

from rl_core.offline import advantage_weights, awr_loss, bc_loss, cql_penalty, expectile_loss


def naive_expectile(q, v, tau):
    total = 0.0
    for qi, vi in zip(q.tolist(), v.tolist()):
        u = qi - vi
        total += (tau if u >= 0 else 1 - tau) * u * u
    return total / len(q)


@pytest.mark.parametrize("tau", [0.1, 0.5, 0.7, 0.9, 0.99])
@pytest.mark.parametrize("B", [1, 7, 64])
def test_expectile_loss_matches_naive_loop(tau, B):
    g = torch.Generator().manual_seed(B)
    q, v = torch.randn(B, generator=g), torch.randn(B, generator=g, requires_grad=True)
    loss, stats = expectile_loss(q, v, tau)
    assert loss.item() == pytest.approx(naive_expectile(q, v, tau), rel=1e-6)
    assert stats["value_loss"] == pytest.approx(loss.item())
    loss.backward()
    assert v.grad is not None and torch.isfinite(v.grad).all()


def test_expectile_half_is_half_mse_and_its_minimiser_is_the_expectile():
    q = torch.tensor([0.0, 1.0, 2.0, 10.0])
    v = torch.full((4,), 1.5)
    assert expectile_loss(q, v, 0.5)[0].item() == pytest.approx(0.5 * ((q - v) ** 2).mean().item())

    def expectile(tau):
        """The tau-expectile m of q by bisection on tau * sum_{q > m}(q - m) = (1 - tau) * sum_{q < m}(m - q)."""
        lo, hi = min(q.tolist()), max(q.tolist())
        for _ in range(100):
            m = (lo + hi) / 2
            above = sum(x - m for x in q.tolist() if x > m)
            below = sum(m - x for x in q.tolist() if x < m)
            lo, hi = (m, hi) if tau * above > (1 - tau) * below else (lo, m)
        return m

    previous = -math.inf
    for tau in (0.5, 0.7, 0.9, 0.99):
        m = expectile(tau)
        V = torch.full((4,), m, requires_grad=True)
        loss, _ = expectile_loss(q, V, tau)
        loss.backward()
        assert V.grad.sum().item() == pytest.approx(0.0, abs=1e-6)  # the expectile minimises the loss
        for d in (-0.1, 0.1):
            assert expectile_loss(q, torch.full((4,), m + d), tau)[0].item() > loss.item()
        assert previous < m < q.max().item()  # a higher tau moves V up towards max(q)
        previous = m
    assert expectile(0.5) == pytest.approx(q.mean().item())


def test_expectile_targets_get_no_gradient():
    q = torch.randn(5, requires_grad=True)
    v = torch.randn(5, requires_grad=True)
    expectile_loss(q, v, 0.7)[0].backward()
    assert q.grad is None and v.grad is not None
    with pytest.raises(ValueError):
        expectile_loss(q, v, 1.0)


@pytest.mark.parametrize("temp", [0.0, 0.5, 3.0, 10.0])
def test_awr_loss_matches_naive_loop(temp):
    g = torch.Generator().manual_seed(0)
    logprobs = (-torch.rand(32, generator=g)).requires_grad_()
    adv = 2 * torch.randn(32, generator=g)
    cap = 20.0
    loss, stats = awr_loss(logprobs, adv, temp, max_weight=cap)
    naive, clipped = 0.0, 0
    for lp, a in zip(logprobs.tolist(), adv.tolist()):
        w = min(math.exp(temp * a), cap)
        clipped += w >= cap
        naive -= w * lp / 32
    assert loss.item() == pytest.approx(naive, rel=1e-5)
    assert stats["weight_clipfrac"] == pytest.approx(clipped / 32)
    loss.backward()  # the weights are constants: the gradient is -w / B per logprob
    w = advantage_weights(adv, temp, cap)
    torch.testing.assert_close(logprobs.grad, -w / 32)


def test_awr_at_zero_temperature_is_behaviour_cloning():
    logprobs = torch.log(torch.tensor([0.2, 0.5, 0.9]))
    adv = torch.tensor([5.0, -3.0, 0.1])
    assert awr_loss(logprobs, adv, 0.0)[0].item() == pytest.approx(bc_loss(logprobs)[0].item())
    assert bc_loss(logprobs)[0].item() == pytest.approx(-logprobs.mean().item())


def naive_cql(q, actions):
    total = 0.0
    for row, a in zip(q.tolist(), actions.tolist()):
        total += math.log(sum(math.exp(x) for x in row)) - row[a]
    return total / len(actions)


@pytest.mark.parametrize("A", [2, 3, 6])
def test_cql_penalty_matches_naive_loop_and_is_nonnegative(A):
    g = torch.Generator().manual_seed(A)
    q = (5 * torch.randn(16, A, generator=g)).requires_grad_()
    actions = torch.randint(A, (16,), generator=g)
    penalty, stats = cql_penalty(q, actions)
    assert penalty.item() == pytest.approx(naive_cql(q, actions), rel=1e-5)
    assert penalty.item() >= 0 and stats["q_logsumexp"] >= stats["q_data"]
    penalty.backward()
    # d/dQ: softmax(Q) minus the one-hot of the data action, averaged over the batch
    expected = (torch.softmax(q.detach(), dim=-1) - torch.nn.functional.one_hot(actions, A)) / 16
    torch.testing.assert_close(q.grad, expected)


def test_cql_penalty_identities():
    # equal Q for every action: logsumexp - Q = log A, whatever the data action
    q = torch.zeros(4, 3)
    assert cql_penalty(q, torch.tensor([0, 1, 2, 0]))[0].item() == pytest.approx(math.log(3))
    # a data action far above the others: penalty -> 0
    q = torch.tensor([[50.0, 0.0, 0.0]])
    assert cql_penalty(q, torch.tensor([0]))[0].item() == pytest.approx(0.0, abs=1e-12)


def test_losses_do_not_modify_inputs():
    q, v = torch.randn(8), torch.randn(8)
    adv, lp = torch.randn(8), -torch.rand(8)
    qa, acts = torch.randn(8, 3), torch.randint(3, (8,))
    copies = [x.clone() for x in (q, v, adv, lp, qa, acts)]
    expectile_loss(q, v, 0.7)
    awr_loss(lp, adv, 3.0)
    cql_penalty(qa, acts)
    bc_loss(lp)
    for x, c in zip((q, v, adv, lp, qa, acts), copies):
        torch.testing.assert_close(x, c)


def test_offline_math_imports_torch_only():
    import subprocess
    import sys
    from pathlib import Path

    code = "import rl_core.offline, sys; print(' '.join(sorted(sys.modules)))"
    mods = set(subprocess.run([sys.executable, "-c", code], cwd=Path(__file__).resolve().parents[2],
                              capture_output=True, text=True, check=True).stdout.split())
    for heavy in ("gymnasium", "transformers", "rlhf", "minari", "rl_core.control"):
        assert heavy not in mods, heavy
