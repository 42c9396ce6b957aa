"""Tier (a) tests of rl_core.kl: estimators vs exact KL by Monte Carlo, shaped rewards vs a loop,
controller update rules."""

import math

import numpy as np
import pytest
import torch

from rl_core.kl import (
    AdaptiveKLController,
    FixedKLController,
    categorical_kl,
    diag_gaussian_kl,
    kl_estimate,
    kl_shaped_rewards,
    ppo_penalty_coef_update,
)


def test_categorical_kl_matches_a_loop_over_actions():
    rng = np.random.default_rng(1)
    lp_, lq_ = rng.normal(size=(4, 5, 3)) * 2, rng.normal(size=(4, 5, 3)) * 2
    got = categorical_kl(torch.tensor(lp_), torch.tensor(lq_))
    assert got.shape == (4, 5)
    for idx in np.ndindex(4, 5):
        zp, zq = lp_[idx], lq_[idx]
        p = [math.exp(x) / sum(math.exp(y) for y in zp) for x in zp]
        q = [math.exp(x) / sum(math.exp(y) for y in zq) for x in zq]
        want = sum(pa * math.log(pa / qa) for pa, qa in zip(p, q))
        assert float(got[idx]) == pytest.approx(want, rel=1e-10, abs=1e-12)
    # KL(p || p) = 0; adding a constant to the logits changes nothing
    torch.testing.assert_close(categorical_kl(torch.tensor(lp_), torch.tensor(lp_) + 3.0),
                               torch.zeros(4, 5, dtype=torch.float64), atol=1e-12, rtol=0)


def test_diag_gaussian_kl_matches_the_per_dimension_formula_and_torch_distributions():
    rng = np.random.default_rng(2)
    mp, mq = rng.normal(size=(6, 3)), rng.normal(size=(6, 3))
    sp, sq = rng.normal(size=3) * 0.5, rng.normal(size=(6, 3)) * 0.5  # broadcast a state-independent log-std
    got = diag_gaussian_kl(torch.tensor(mp), torch.tensor(sp), torch.tensor(mq), torch.tensor(sq))
    for i in range(6):
        want = sum(sq[i, d] - sp[d] + (math.exp(2 * sp[d]) + (mp[i, d] - mq[i, d]) ** 2) / (2 * math.exp(2 * sq[i, d]))
                   - 0.5 for d in range(3))
        assert float(got[i]) == pytest.approx(want, rel=1e-10)
    p = torch.distributions.Normal(torch.tensor(mp), torch.tensor(sp).exp().expand(6, 3))
    q = torch.distributions.Normal(torch.tensor(mq), torch.tensor(sq).exp())
    torch.testing.assert_close(got, torch.distributions.kl_divergence(p, q).sum(-1))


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


# ------------------------------------------------------------------ estimators: value AND gradient, exactly
# A tiny categorical policy pi = softmax(theta) over K outcomes against a fixed ref. Expectations over x ~ pi
# (or x ~ pi_old) are computed by exact enumeration; the "true" values are KL(pi || ref) and its autograd
# gradient. Two uses of an estimator k(x):
#   in the reward (score function): per-sample gradient g(x) = k(x) * grad log pi(x), k a constant;
#   in the loss (pathwise):        per-sample gradient g(x) = grad_theta k(x; theta) with x held fixed.
# Variances are per-sample: Var[k(x)] and E||g(x) - E g||^2.
from rl_core.kl import kl_loss, kl_loss_terms  # noqa: E402
from rl_core.losses import policy_gradient_loss  # noqa: E402

ESTIMATORS = [("k1", False), ("k2", False), ("k3", False), ("k3", True)]  # (kind, importance_correction)


def _name(kind, corr):
    return f"{kind}+ratio" if corr else kind


def _policy(seed, near):
    g = torch.Generator().manual_seed(seed)
    ref_logits = torch.randn(6, generator=g, dtype=torch.float64)
    theta0 = ref_logits + (0.3 if near else 1.5) * torch.randn(6, generator=g, dtype=torch.float64)
    old_logits = theta0 + 0.5 * torch.randn(6, generator=g, dtype=torch.float64)
    return theta0, torch.log_softmax(ref_logits, 0), torch.log_softmax(old_logits, 0)


def _exact_kl_and_grad(theta0, ref_lp):
    theta = theta0.clone().requires_grad_()
    lp = torch.log_softmax(theta, 0)
    kl = (lp.exp() * (lp - ref_lp)).sum()
    (grad,) = torch.autograd.grad(kl, theta)
    return float(kl.detach()), grad


def _per_sample(theta0, ref_lp, kind, corr, use, sample_lp=None):
    """Per-outcome value k(x) and gradient g(x) [K, K] (row x), samples from exp(sample_lp) (default pi)."""
    K = theta0.numel()
    values, grads = [], []
    for x in range(K):
        theta = theta0.clone().requires_grad_()
        lp = torch.log_softmax(theta, 0)
        old = None if sample_lp is None else sample_lp[x : x + 1]
        k = kl_loss_terms(lp[x : x + 1], ref_lp[x : x + 1], kind, old_logprobs=old, importance_correction=corr)
        if use == "loss":
            (g,) = torch.autograd.grad(k.sum(), theta)
        else:  # reward: the estimator is a number; its gradient is through log pi alone
            (g,) = torch.autograd.grad(k.detach().sum() * lp[x], theta)
        values.append(float(k.detach()))
        grads.append(g)
    return torch.tensor(values, dtype=torch.float64), torch.stack(grads)


def kl_estimator_table(seed=0, near=False):
    """Rows (estimator, use, sampling) -> value bias, |grad bias| / |grad KL|, value var, grad var."""
    theta0, ref_lp, old_lp = _policy(seed, near)
    kl, grad = _exact_kl_and_grad(theta0, ref_lp)
    pi = torch.softmax(theta0, 0)
    rows = []
    for sampling, w, sample_lp in (("on-policy", pi, None), ("off-policy", old_lp.exp(), old_lp)):
        for kind, corr in ESTIMATORS:
            for use in ("reward", "loss"):
                if use == "reward" and (corr or sampling == "off-policy"):
                    continue  # the ratio only matters through its gradient; reward use is on-policy (RLHF)
                values, grads = _per_sample(theta0, ref_lp, kind, corr, use, sample_lp)
                mean_v = float((w * values).sum())
                mean_g = (w[:, None] * grads).sum(0)
                rows.append({
                    "estimator": _name(kind, corr), "use": use, "sampling": sampling,
                    "value_bias": mean_v - kl,
                    "grad_bias": float((mean_g - grad).norm() / grad.norm()),
                    "value_var": float((w * (values - mean_v) ** 2).sum()),
                    "grad_var": float((w * ((grads - mean_g) ** 2).sum(1)).sum()),
                    "mean_grad": mean_g,
                })
    return {"kl": kl, "grad_norm": float(grad.norm()), "rows": rows, "theta0": theta0, "ref_lp": ref_lp}


def format_table(t):
    lines = [f"KL(pi||ref) = {t['kl']:.4f}, |grad KL| = {t['grad_norm']:.4f}",
             "| estimator | use | sampling | value bias | grad bias (rel.) | value var | grad var |",
             "|---|---|---|---|---|---|---|"]
    for r in t["rows"]:
        lines.append(f"| {r['estimator']} | {r['use']} | {r['sampling']} | {r['value_bias']:+.4f} | "
                     f"{r['grad_bias']:.4f} | {r['value_var']:.4f} | {r['grad_var']:.4f} |")
    return "\n".join(lines)


def _row(t, est, use, sampling="on-policy"):
    return next(r for r in t["rows"] if (r["estimator"], r["use"], r["sampling"]) == (est, use, sampling))


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("near", [True, False])
def test_estimator_value_and_gradient_bias_exact(seed, near):
    t = kl_estimator_table(seed, near)
    tol = 1e-10
    # values (on-policy): k1 and k3 unbiased, k2 biased (it is the second-order term only)
    assert abs(_row(t, "k1", "reward")["value_bias"]) < tol
    assert abs(_row(t, "k3", "reward")["value_bias"]) < tol
    assert abs(_row(t, "k2", "reward")["value_bias"]) > 1e-4
    # gradients. In the reward: only k1 is the exact gradient.
    assert _row(t, "k1", "reward")["grad_bias"] < tol
    assert _row(t, "k2", "reward")["grad_bias"] > 1e-3
    assert _row(t, "k3", "reward")["grad_bias"] > 1e-3
    # In the loss: k1 has expected gradient exactly 0 (E[grad log pi] = 0): bias 100%
    assert _row(t, "k1", "loss")["mean_grad"].abs().max() < tol
    assert _row(t, "k1", "loss")["grad_bias"] == pytest.approx(1.0, abs=1e-10)
    # k2 in the loss is the exact gradient; k3 is not ...
    assert _row(t, "k2", "loss")["grad_bias"] < tol
    assert _row(t, "k3", "loss")["grad_bias"] > 1e-3
    # ... it is exactly the gradient of the FORWARD KL(ref || pi) = sum ref (log ref - log pi)
    theta = t["theta0"].clone().requires_grad_()
    fwd = (t["ref_lp"].exp() * (t["ref_lp"] - torch.log_softmax(theta, 0))).sum()
    (g_fwd,) = torch.autograd.grad(fwd, theta)
    torch.testing.assert_close(_row(t, "k3", "loss")["mean_grad"], g_fwd, atol=1e-12, rtol=1e-10)
    # k3 times the ratio: exact gradient on-policy AND from pi_old's samples; unbiased value off-policy too
    assert _row(t, "k3+ratio", "loss")["grad_bias"] < tol
    assert _row(t, "k3+ratio", "loss", "off-policy")["grad_bias"] < tol
    assert abs(_row(t, "k3+ratio", "loss", "off-policy")["value_bias"]) < tol
    # plain k3 on pi_old's samples is biased in value and gradient; k2 too
    assert abs(_row(t, "k3", "loss", "off-policy")["value_bias"]) > 1e-4
    assert _row(t, "k2", "loss", "off-policy")["grad_bias"] > 1e-3


def test_estimator_gradients_by_sampling_through_the_library():
    """The enumeration above agrees with actual sampling through kl_loss / policy_gradient_loss."""
    t = kl_estimator_table(0, near=False)
    theta0, ref_lp = t["theta0"], t["ref_lp"]
    g = torch.Generator().manual_seed(7)
    n = 400_000
    x = torch.multinomial(torch.softmax(theta0, 0), n, replacement=True, generator=g)
    for kind, corr in ESTIMATORS:
        for use in ("loss", "reward"):
            if use == "reward" and corr:
                continue
            theta = theta0.clone().requires_grad_()
            lp = torch.log_softmax(theta, 0)[x]
            if use == "loss":
                loss, _ = kl_loss(lp, ref_lp[x], None, kind, importance_correction=corr)
            else:  # KL as a (negative) reward: REINFORCE with advantage -k
                k = kl_loss_terms(lp, ref_lp[x], kind)
                loss, _ = policy_gradient_loss(lp, -k)
            (grad,) = torch.autograd.grad(loss, theta)
            want = _row(t, _name(kind, corr), use)
            # standard error of the mean gradient from the exact per-sample variance
            se = math.sqrt(want["grad_var"] / n)
            assert float((grad - want["mean_grad"]).norm()) < 6 * se + 1e-9, (kind, corr, use)


def test_print_kl_table(capsys):
    """The table of docs/kl.md: `pytest tests/rl_core/test_kl.py -k print_kl_table -s`."""
    for near in (True, False):
        t = kl_estimator_table(0, near)
        with capsys.disabled():
            print(f"\n### pi {'near' if near else 'far from'} ref (seed 0)\n" + format_table(t))
