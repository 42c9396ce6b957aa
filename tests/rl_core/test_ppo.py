"""Tests of rl_core.ppo.ppo_update on a tiny linear categorical policy (no LM, no gym)."""

import copy

import pytest
import torch

from rl_core.losses import ppo_clip_loss
from rl_core.ppo import ppo_update

N, T, D, A = 32, 5, 4, 3


class TinyPolicy(torch.nn.Module):
    """Linear softmax policy and linear critic over features ``obs [..., D]``."""

    def __init__(self, seed=0):
        super().__init__()
        torch.manual_seed(seed)
        self.pi = torch.nn.Linear(D, A).double()
        self.v = torch.nn.Linear(D, 1).double()

    def dist(self, obs):
        return torch.distributions.Categorical(logits=self.pi(obs))

    def evaluate(self, mb):
        d = self.dist(mb["obs"])
        return d.log_prob(mb["actions"]), d.entropy(), self.v(mb["obs"]).squeeze(-1)

    def evaluate_policy_only(self, mb):
        return self.dist(mb["obs"]).log_prob(mb["actions"]), None, None


def make_batch(policy, seed=0, seq=True, per_row_mask=False):
    g = torch.Generator().manual_seed(seed)
    shape = (N, T) if seq else (N,)
    obs = torch.randn(*shape, D, generator=g, dtype=torch.float64)
    with torch.no_grad():
        d = policy.dist(obs)
        actions = torch.multinomial(d.probs.reshape(-1, A), 1, generator=g).reshape(shape)
        old_logprobs = d.log_prob(actions)
        old_values = policy.v(obs).squeeze(-1)
    advantages = torch.randn(*shape, generator=g, dtype=torch.float64)
    batch = dict(
        obs=obs,
        actions=actions,
        old_logprobs=old_logprobs,
        old_values=old_values,
        advantages=advantages,
        returns=old_values + advantages + 0.1 * torch.randn(*shape, generator=g, dtype=torch.float64),
    )
    if seq:
        lengths = torch.randint(1, T + 1, (N,), generator=g)
        mask = (torch.arange(T)[None, :] < lengths[:, None]).double()
        batch["mask"] = (lengths > 1).double() if per_row_mask else mask
    return batch


def surrogate(policy, batch):
    with torch.no_grad():
        lp, _, _ = policy.evaluate(batch)
        return ppo_clip_loss(lp, batch["old_logprobs"], batch["advantages"], 0.2, batch.get("mask"))[0].item()


def params_vec(module):
    return torch.cat([p.detach().reshape(-1) for p in module.parameters()])


def counting(optimizer):
    calls = []
    step = optimizer.step

    def wrapped(*args, **kwargs):
        calls.append(1)
        return step(*args, **kwargs)

    optimizer.step = wrapped
    return calls


KEYS = {"policy_loss", "value_loss", "entropy", "approx_kl", "clipfrac", "ratio", "loss",
        "explained_variance", "n_minibatches", "early_stopped", "grad_norm"}


def test_update_decreases_loss_and_changes_params():
    policy = TinyPolicy()
    batch = make_batch(policy)
    snapshot = {k: v.clone() for k, v in batch.items()}
    before, p0 = surrogate(policy, batch), params_vec(policy)
    opt = torch.optim.Adam(policy.parameters(), lr=1e-2)
    stats = ppo_update(policy.evaluate, batch, opt, policy.parameters(), n_epochs=4, minibatch_size=8,
                       ent_coef=0.01, generator=torch.Generator().manual_seed(0))
    assert surrogate(policy, batch) < before
    assert not torch.equal(params_vec(policy), p0)
    assert set(stats) == KEYS
    assert all(isinstance(v, float) for v in stats.values())
    assert stats["n_minibatches"] == 16.0 and stats["early_stopped"] == 0.0
    assert stats["grad_norm"] > 0 and 0 <= stats["clipfrac"] <= 1
    for k, v in snapshot.items():  # the batch is not modified
        assert torch.equal(batch[k], v)


def test_value_loss_decreases():
    policy = TinyPolicy()
    batch = make_batch(policy)
    opt = torch.optim.Adam(policy.parameters(), lr=2e-2)
    first = ppo_update(policy.evaluate, batch, opt, policy.parameters(), n_epochs=1, minibatch_size=N)
    for _ in range(10):
        last = ppo_update(policy.evaluate, batch, opt, policy.parameters(), n_epochs=1, minibatch_size=N)
    assert last["value_loss"] < first["value_loss"]


def test_target_kl_early_stop_before_step():
    policy = TinyPolicy()
    batch = make_batch(policy)
    opt = torch.optim.Adam(policy.parameters(), lr=0.1)
    steps = counting(opt)
    stats = ppo_update(policy.evaluate, batch, opt, policy.parameters(), n_epochs=10, minibatch_size=8,
                       target_kl=1e-4, generator=torch.Generator().manual_seed(0))
    assert stats["early_stopped"] == 1.0
    assert 1 <= stats["n_minibatches"] < 40
    assert len(steps) == stats["n_minibatches"]  # the offending minibatch took no step
    assert all(p.grad is None for p in policy.parameters())  # its gradients were discarded


def test_target_kl_stop_on_first_minibatch_reports_its_stats():
    policy = TinyPolicy()
    batch = make_batch(policy)
    p0 = params_vec(policy)
    opt = torch.optim.SGD(policy.parameters(), lr=0.1)
    stats = ppo_update(policy.evaluate, batch, opt, policy.parameters(), n_epochs=1, minibatch_size=8,
                       target_kl=-1.0)  # approx_kl = 0 > -1.5: stops at once
    assert stats["n_minibatches"] == 0.0 and stats["early_stopped"] == 1.0 and stats["grad_norm"] == 0.0
    assert stats["approx_kl"] == 0.0
    assert torch.equal(params_vec(policy), p0)


@pytest.mark.parametrize("micro_batch_size", [1, 3, 8])
def test_micro_batching_gives_same_gradient_and_step(micro_batch_size):
    base = TinyPolicy(seed=1)
    batch = make_batch(base, seed=1)
    kwargs = dict(n_epochs=2, minibatch_size=16, normalize_advantages=True, value_clip_eps=0.2,
                  ent_coef=0.01, max_grad_norm=0.5)
    results = []
    for mbs in (None, micro_batch_size):
        policy = copy.deepcopy(base)
        opt = torch.optim.SGD(policy.parameters(), lr=0.5)
        stats = ppo_update(policy.evaluate, batch, opt, policy.parameters(), micro_batch_size=mbs,
                           generator=torch.Generator().manual_seed(3), **kwargs)
        results.append((policy, stats))
    (p_full, s_full), (p_micro, s_micro) = results
    torch.testing.assert_close(params_vec(p_micro), params_vec(p_full), atol=1e-6, rtol=0)
    for k in s_full:
        assert s_micro[k] == pytest.approx(s_full[k], abs=1e-6), k

    # the raw accumulated gradient of one full-batch minibatch (no clipping, no step size)
    grads = []
    for mbs in (None, micro_batch_size):
        policy = copy.deepcopy(base)
        opt = torch.optim.SGD(policy.parameters(), lr=0.0)
        ppo_update(policy.evaluate, batch, opt, policy.parameters(), n_epochs=1, minibatch_size=N,
                   micro_batch_size=mbs, max_grad_norm=None, value_clip_eps=0.2, ent_coef=0.01)
        grads.append(torch.cat([p.grad.reshape(-1) for p in policy.parameters()]))
    torch.testing.assert_close(grads[1], grads[0], atol=1e-6, rtol=0)


def test_policy_only_evaluate_values_none():
    policy = TinyPolicy()
    batch = make_batch(policy)
    for k in ("returns", "old_values"):
        batch.pop(k)
    v0 = params_vec(policy.v)
    opt = torch.optim.Adam(policy.parameters(), lr=1e-2)
    before = surrogate(policy, batch)
    stats = ppo_update(policy.evaluate_policy_only, batch, opt, policy.parameters(), n_epochs=2,
                       minibatch_size=16)
    assert "value_loss" not in stats and "entropy" not in stats and "explained_variance" not in stats
    assert surrogate(policy, batch) < before
    assert torch.equal(params_vec(policy.v), v0)  # no critic gradient at all


@pytest.mark.parametrize("loss_kind", ["pg", "kl_penalty"])
def test_other_loss_kinds(loss_kind):
    policy = TinyPolicy()
    batch = make_batch(policy)
    before = surrogate(policy, batch)
    opt = torch.optim.Adam(policy.parameters(), lr=1e-2)
    n_epochs, mb = (1, N) if loss_kind == "pg" else (3, 8)
    stats = ppo_update(policy.evaluate, batch, opt, policy.parameters(), n_epochs=n_epochs,
                       minibatch_size=mb, loss_kind=loss_kind, old_kl_coef=0.5)
    assert surrogate(policy, batch) < before
    assert "clipfrac" not in stats and {"approx_kl", "ratio", "policy_loss"} <= set(stats)
    if loss_kind == "pg":  # one minibatch, evaluated before its step: on-policy
        assert stats["approx_kl"] == pytest.approx(0.0, abs=1e-12) and stats["ratio"] == pytest.approx(1.0)


def test_callables_lr_and_shapes():
    policy = TinyPolicy()
    opt = torch.optim.SGD(policy.parameters(), lr=1.0)
    calls = {"backward": 0, "clip": 0}

    def backward(loss):
        calls["backward"] += 1
        loss.backward()

    def clip(params, max_norm):
        calls["clip"] += 1
        assert max_norm == 0.3
        return torch.nn.utils.clip_grad_norm_(params, max_norm)

    # per-row mask [N] with [N, T] logprobs, per-row advantages [N]
    batch = make_batch(policy, per_row_mask=True)
    batch["advantages"] = batch["advantages"][:, 0].clone()
    stats = ppo_update(policy.evaluate, batch, opt, policy.parameters(), n_epochs=1, minibatch_size=8,
                       micro_batch_size=4, max_grad_norm=0.3, lr=0.123, backward=backward, clip_grad_norm=clip)
    assert all(g["lr"] == 0.123 for g in opt.param_groups)
    assert calls == {"backward": 8, "clip": 4}
    assert stats["n_minibatches"] == 4.0


def test_control_shaped_batch_and_determinism():
    """One action per sample ([N] logprobs), as the Gymnasium agents use it."""
    outs = []
    for _ in range(2):
        policy = TinyPolicy(seed=2)
        batch = make_batch(policy, seed=2, seq=False)
        opt = torch.optim.Adam(policy.parameters(), lr=1e-2)
        stats = ppo_update(policy.evaluate, batch, opt, policy.parameters(), n_epochs=2, minibatch_size=10,
                           generator=torch.Generator().manual_seed(5))
        outs.append((params_vec(policy), stats))
    assert torch.equal(outs[0][0], outs[1][0]) and outs[0][1] == outs[1][1]
    assert outs[0][1]["n_minibatches"] == 8.0  # 32 rows in minibatches of 10 -> 4 per epoch
    assert -10 < outs[0][1]["explained_variance"] <= 1


def test_errors():
    policy = TinyPolicy()
    batch = make_batch(policy)
    opt = torch.optim.SGD(policy.parameters(), lr=0.1)
    run = lambda b, **kw: ppo_update(policy.evaluate, b, opt, policy.parameters(), n_epochs=1,
                                     minibatch_size=8, **kw)
    with pytest.raises(ValueError):
        run(batch, loss_kind="dpo")
    with pytest.raises(KeyError):
        run({k: v for k, v in batch.items() if k != "advantages"})
    with pytest.raises(ValueError):
        run({**batch, "obs": batch["obs"][:-1]})
    with pytest.raises(KeyError):
        run({k: v for k, v in batch.items() if k not in ("returns", "old_values")})
    with pytest.raises(ValueError):
        run({k: v for k, v in batch.items() if k != "old_values"}, value_clip_eps=0.2)
