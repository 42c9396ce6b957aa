"""ppo_update with GRPO's loss aggregations and the importance-corrected KL: with micro-batching, one
optimizer step equals one step on rl_core.losses.grpo_loss over the whole minibatch."""

import pytest
import torch

from rl_core.losses import GRPO_LOSS_TYPES, grpo_loss
from rl_core.ppo import ppo_update


def _batch(seed=0, N=6, T=5):
    g = torch.Generator().manual_seed(seed)
    theta0 = torch.randn(N, T, generator=g) * 0.3
    old = -1.0 + 0.2 * torch.randn(N, T, generator=g)
    ref = -1.0 + 0.3 * torch.randn(N, T, generator=g)
    mask = torch.ones(N, T)
    mask[0, 2:] = 0
    mask[3, 4:] = 0
    mask[4, 1:] = 0
    adv = torch.randn(N, generator=g)
    return theta0, {"old_logprobs": old, "ref_logprobs": ref, "mask": mask, "advantages": adv,
                    "row": torch.arange(N)}


def _step(theta0, batch, micro, **kw):
    """One SGD step (lr 1) on logprobs = old_logprobs + theta[row]: the parameter change is -grad."""
    theta = torch.nn.Parameter(theta0.clone())
    opt = torch.optim.SGD([theta], lr=1.0)

    def evaluate(mb):
        return mb["old_logprobs"] + theta[mb["row"]], None, None

    ppo_update(evaluate, batch, opt, [theta], n_epochs=1, minibatch_size=6, micro_batch_size=micro,
               max_grad_norm=None, generator=torch.Generator().manual_seed(0), **kw)
    return theta0 - theta.detach()


@pytest.mark.parametrize("agg", GRPO_LOSS_TYPES)
@pytest.mark.parametrize("micro", [None, 2, 4])
@pytest.mark.parametrize("corr", [True, False])
def test_micro_batched_update_is_the_whole_minibatch_loss(agg, micro, corr):
    theta0, batch = _batch()
    got = _step(theta0, batch, micro, clip_eps=0.2, ref_kl_coef=0.1, loss_aggregation=agg,
                ref_kl_importance_correction=corr, max_completion_length=8)
    theta = theta0.clone().requires_grad_()
    lp = batch["old_logprobs"] + theta
    if agg == "bnpo" and micro:  # bnpo: the mean of the micro-batches' own token means, in ppo_update's order
        perm = torch.randperm(6, generator=torch.Generator().manual_seed(0))
        parts = []
        for i in range(0, 6, micro):
            r = perm[i:i + micro]
            parts.append(grpo_loss(lp[r], batch["old_logprobs"][r], batch["advantages"][r, None], batch["mask"][r],
                                   loss_type="bnpo", ref_logprobs=batch["ref_logprobs"][r], kl_coef=0.1,
                                   kl_importance_correction=corr)[0])
        loss = sum(parts) / len(parts)
    else:
        loss, _ = grpo_loss(lp, batch["old_logprobs"], batch["advantages"][:, None], batch["mask"], loss_type=agg,
                            ref_logprobs=batch["ref_logprobs"], kl_coef=0.1, kl_importance_correction=corr,
                            max_completion_length=8)
    (want,) = torch.autograd.grad(loss, theta)
    torch.testing.assert_close(got, want, atol=1e-6, rtol=1e-5)


def test_dapo_path_equals_the_grpo_loss_route():
    """The default (dapo, ppo_clip_loss + token-mean KL) and the grpo_loss route give the same step."""
    theta0, batch = _batch(1)
    a = _step(theta0, batch, 2, ref_kl_coef=0.1)
    b = _step(theta0, batch, 2, ref_kl_coef=0.1, clip_eps_high=0.2)  # forces the grpo_loss route
    torch.testing.assert_close(a, b, atol=1e-6, rtol=1e-5)


def test_kl_correction_changes_the_step_and_bad_aggregation():
    theta0, batch = _batch(2)
    a = _step(theta0, batch, None, ref_kl_coef=0.5)
    b = _step(theta0, batch, None, ref_kl_coef=0.5, ref_kl_importance_correction=False)
    assert (a - b).abs().max() > 1e-4
    with pytest.raises(ValueError, match="loss_aggregation"):
        _step(theta0, batch, None, loss_aggregation="token")
    with pytest.raises(ValueError, match="max_completion_length"):
        _step(theta0, batch, None, loss_aggregation="dr_grpo")
