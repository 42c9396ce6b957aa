"""Tier (a) tests of rl_core.trust_region: CG against a dense solve, the Fisher-vector product of the exact
distribution KL against an explicit Fisher summed over every action (categorical) or in closed form
(Gaussian), the k3 fallback against the empirical Fisher of per-sample score vectors, the natural step's KL
and the line search."""

import math

import pytest
import torch
from torch import nn

from rl_core.kl import categorical_kl, diag_gaussian_kl
from rl_core.trust_region import (
    backtracking_line_search,
    conjugate_gradient,
    fisher_vector_product,
    natural_step,
    policy_kl,
    trust_region_update,
)


def _spd(n, seed=0, cond=50.0):
    g = torch.Generator().manual_seed(seed)
    q, _ = torch.linalg.qr(torch.randn(n, n, generator=g, dtype=torch.float64))
    eig = torch.logspace(0, math.log10(cond), n, dtype=torch.float64)
    return q @ torch.diag(eig) @ q.T, torch.randn(n, generator=g, dtype=torch.float64)


@pytest.mark.parametrize("n", [1, 3, 8])
def test_conjugate_gradient_matches_dense_solve(n):
    a, b = _spd(n, seed=n)
    x = conjugate_gradient(lambda v: a @ v, b, iters=n + 5, tol=1e-30)
    torch.testing.assert_close(x, torch.linalg.solve(a, b), rtol=1e-8, atol=1e-10)


def test_conjugate_gradient_error_falls_in_the_a_norm():
    # CG minimises the A-norm of the error over growing Krylov spaces: monotone in k, exact at k = n
    a, b = _spd(20, seed=3, cond=1e3)
    exact = torch.linalg.solve(a, b)

    def err(k):
        e = conjugate_gradient(lambda v: a @ v, b, iters=k, tol=0) - exact
        return float(e @ a @ e)

    errs = [err(k) for k in (0, 2, 5, 10, 25)]
    assert all(x > y for x, y in zip(errs, errs[1:]))
    assert errs[-1] < 1e-6 * errs[0]


class TinyPolicy(nn.Module):
    """Categorical policy over 3 actions from a 2-d observation (linear logits), float64."""

    def __init__(self):
        super().__init__()
        self.lin = nn.Linear(2, 3).double()

    def logprobs(self, obs, actions):
        return torch.log_softmax(self.lin(obs), -1).gather(-1, actions[:, None]).squeeze(-1)

    def logprobs_and_kl(self, obs, actions, old_logits):
        return self.logprobs(obs, actions), categorical_kl(old_logits, self.lin(obs))


def _data(n=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, 2, generator=g, dtype=torch.float64), torch.randint(0, 3, (n,), generator=g)


def _check_fvp(fvp, fisher, damping):
    g = torch.Generator().manual_seed(1)
    for _ in range(3):
        v = torch.randn(fisher.shape[0], generator=g, dtype=torch.float64)
        torch.testing.assert_close(fvp(v), fisher @ v + damping * v, rtol=1e-9, atol=1e-12)


def _score(logprob, params):
    return torch.cat([g.reshape(-1) for g in torch.autograd.grad(logprob, params)])


@pytest.mark.parametrize("exact_kl", [True, False])
def test_fisher_vector_product_equals_the_explicit_fisher(exact_kl):
    # exact KL: F = mean_i sum_a pi(a|s_i) score(a, s_i) score(a, s_i)^T, the expectation over actions done
    # exactly; the k3 fallback: the empirical Fisher mean_i score(a_i, s_i) score(a_i, s_i)^T of the samples
    torch.manual_seed(0)
    pi = TinyPolicy()
    obs, actions = _data()
    params = list(pi.parameters())
    n_params = sum(p.numel() for p in params)
    fisher = torch.zeros(n_params, n_params, dtype=torch.float64)
    for i in range(len(obs)):
        for a in (range(3) if exact_kl else [int(actions[i])]):
            lp = pi.logprobs(obs[i:i + 1], torch.tensor([a])).sum()
            score = _score(lp, params)
            weight = math.exp(float(lp.detach())) if exact_kl else 1.0
            fisher += weight * torch.outer(score, score) / len(obs)
    damping = 0.1
    if exact_kl:
        kl = pi.logprobs_and_kl(obs, actions, pi.lin(obs).detach())[1].mean()
    else:
        kl = policy_kl(pi.logprobs(obs, actions), pi.logprobs(obs, actions).detach())
    _check_fvp(fisher_vector_product(kl, params, damping), fisher, damping)


def test_fisher_vector_product_of_the_gaussian_kl_equals_the_closed_form_fisher():
    # diagonal Gaussian, mean = W s + b, state-independent log_std: the Fisher is
    # mean_i J_i^T diag(sigma^-2) J_i in the mean's parameters, 2 I in log_std, and 0 across (a standard result)
    torch.manual_seed(0)
    lin = nn.Linear(2, 2).double()
    log_std = nn.Parameter(torch.tensor([0.3, -0.5], dtype=torch.float64))
    params = [*lin.parameters(), log_std]
    obs, _ = _data()
    n_mean = sum(p.numel() for p in lin.parameters())
    fisher = torch.zeros(n_mean + 2, n_mean + 2, dtype=torch.float64)
    for i in range(len(obs)):
        for d in range(2):
            jac = torch.cat([g.reshape(-1) for g in torch.autograd.grad(lin(obs[i])[d], list(lin.parameters()))])
            fisher[:n_mean, :n_mean] += torch.outer(jac, jac) * math.exp(-2 * float(log_std[d].detach())) / len(obs)
    fisher[n_mean:, n_mean:] = 2 * torch.eye(2, dtype=torch.float64)
    old_mean, old_log_std = lin(obs).detach(), log_std.detach().clone()
    kl = diag_gaussian_kl(old_mean, old_log_std, lin(obs), log_std).mean()
    _check_fvp(fisher_vector_product(kl, params, 0.05), fisher, 0.05)


def test_natural_step_lands_on_the_kl_radius_to_second_order():
    torch.manual_seed(0)
    pi = TinyPolicy()
    obs, actions = _data(64)
    params = list(pi.parameters())
    old_logits = pi.lin(obs).detach()
    fvp = fisher_vector_product(pi.logprobs_and_kl(obs, actions, old_logits)[1].mean(), params, 0.0)
    direction = torch.randn(sum(p.numel() for p in params), dtype=torch.float64)
    max_kl = 1e-5
    step = natural_step(direction, fvp(direction).detach(), max_kl)
    assert 0.5 * float(step @ fvp(step)) == pytest.approx(max_kl, rel=1e-9)
    x0 = torch.nn.utils.parameters_to_vector(params).detach()
    torch.nn.utils.vector_to_parameters(x0 + step, params)
    with torch.no_grad():
        kl = float(pi.logprobs_and_kl(obs, actions, old_logits)[1].mean())
    assert kl == pytest.approx(max_kl, rel=0.05)  # the quadratic model is accurate for a small radius


def test_backtracking_line_search_naive():
    # objective peaks at x = 1; kl = x^2. From 0 with full step 4: 4 (kl 16 too big), 2 (objective 0, no
    # improvement over 0), 1 (accept: kl 1 <= 1.5, objective 1)
    def evaluate(x):
        v = float(x[0])
        return 1 - (v - 1) ** 2, v * v

    x, stats = backtracking_line_search(evaluate, torch.zeros(1), torch.tensor([4.0]), 0.0, 1.5, shrink=0.5)
    assert float(x[0]) == 1.0 and stats["backtracks"] == 2 and stats["accepted"] == 1.0
    assert stats["step_fraction"] == 0.25 and stats["approx_kl"] == 1.0
    x, stats = backtracking_line_search(evaluate, torch.zeros(1), torch.tensor([-4.0]), 0.0, 1.5, shrink=0.5)
    assert float(x[0]) == 0.0 and stats["accepted"] == 0.0


@pytest.mark.parametrize("exact_kl", [True, False])
@pytest.mark.parametrize("kind", ["trpo", "npg"])
def test_trust_region_update_improves_surrogate_within_kl(kind, exact_kl):
    torch.manual_seed(0)
    pi = TinyPolicy()
    obs, actions = _data(128, seed=2)
    old = pi.logprobs(obs, actions).detach()
    old_logits = pi.lin(obs).detach()
    adv = torch.randn(128, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    before = [p.detach().clone() for p in pi.parameters()]

    def policy_fn():
        return pi.logprobs_and_kl(obs, actions, old_logits) if exact_kl else (pi.logprobs(obs, actions), None)

    stats = trust_region_update(policy_fn, old, adv, list(pi.parameters()), max_kl=0.01, kind=kind)
    assert stats["accepted"] == 1.0 and stats["improvement"] > 0
    if kind == "trpo":
        assert stats["approx_kl"] <= 0.01
    else:
        assert stats["approx_kl"] == pytest.approx(0.01, rel=0.5)
    assert any(not torch.equal(b, p) for b, p in zip(before, pi.parameters()))
    with torch.no_grad():
        lp, kl = policy_fn()
        measured = float(kl.mean()) if exact_kl else float(policy_kl(lp, old))
    assert measured == pytest.approx(stats["approx_kl"])
