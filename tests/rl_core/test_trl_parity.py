"""TRL 1.20 parity of the core's losses: the same batch through TRL's own loss code and through rl_core,
loss and gradients equal to 1e-5.

TRL keeps these losses inside trainer methods. Each test drives the method itself -- unbound, with a
stand-in ``self`` that carries exactly the attributes the method reads, and a stand-in model that returns
a fixed leaf tensor (logits or per-token log-probs) -- so no trainer, dataset or tokenizer is built and the
code under comparison is TRL's, line for line. Gradients are taken with respect to that leaf on both sides.

* GRPO: ``GRPOTrainer._compute_loss`` (loss types grpo, dapo, dr_grpo, bnpo; with and without the KL term,
  with and without ``use_bias_correction_kl``; asymmetric clipping) vs ``rl_core.losses.grpo_loss``.
* KTO: ``KTOTrainer._compute_loss`` (kto, apo_zero_unpaired; KL reference point from mismatched pairs;
  desirable / undesirable weights) vs ``rl_core.preference.kto_loss``.
* CPO / SimPO: ``CPOTrainer.get_batch_loss_metrics`` with its real ``concatenated_forward`` (length
  averaging, behaviour-cloning NLL) vs ``rl_core.preference.cpo_loss`` / ``simpo_loss``.
* ORPO: ``ORPOTrainer.get_batch_loss_metrics`` with its real ``concatenated_forward`` vs
  ``rl_core.preference.orpo_loss``.

DPO's kinds are compared with TRL's DPOTrainer on a tiny model in tests/rlhf/test_dpo.py.
"""

from __future__ import annotations

from collections import defaultdict
from types import MethodType, SimpleNamespace

import pytest
import torch
import torch.nn.functional as F

from rl_core.losses import grpo_loss
from rl_core.preference import cpo_loss, kto_loss, orpo_loss, simpo_loss

pytest.importorskip("trl")

ATOL = 1e-5


class _Accelerator:
    """What the loss methods ask of accelerate on one process: identity gathers, device, world size 1."""

    device = torch.device("cpu")
    num_processes = 1
    sync_gradients = True

    def gather(self, x):
        return x

    gather_for_metrics = gather

    def reduce(self, x, reduction="sum"):
        return x


def _close(ours, theirs, what):
    torch.testing.assert_close(ours, theirs, atol=ATOL, rtol=1e-5, msg=what)


# ------------------------------------------------------------------------------------------------ GRPO
def _grpo_batch(seed=0, B=6, T=7):
    g = torch.Generator().manual_seed(seed)
    logps = torch.randn(B, T, generator=g) * 0.5 - 1.5
    old = logps + 0.3 * torch.randn(B, T, generator=g)  # off-policy enough that both clips trigger
    ref = logps + 0.4 * torch.randn(B, T, generator=g)
    adv = torch.randn(B, generator=g)
    mask = torch.ones(B, T)
    mask[0, 4:] = 0
    mask[2, 1:] = 0
    mask[3, 6:] = 0
    return logps, old, ref, adv, mask


def _trl_grpo(logps, old, ref, adv, mask, *, loss_type, beta, bias_correction, eps_low, eps_high,
              max_completion_length, num_items):
    from trl.trainer.grpo_trainer import GRPOTrainer

    leaf = logps.clone().requires_grad_()
    B, T = logps.shape
    stub = SimpleNamespace(
        _get_per_token_logps_and_entropies=lambda *a, **k: (leaf, torch.zeros_like(leaf), None),
        aux_loss_enabled=False, top_entropy_quantile=1.0, use_vllm=False, off_policy_mask_threshold=None,
        importance_sampling_level="token", beta=beta, loss_type=loss_type, epsilon_low=eps_low,
        epsilon_high=eps_high, model=SimpleNamespace(training=True), current_gradient_accumulation_steps=1,
        max_completion_length=max_completion_length, accelerator=_Accelerator(), _entropy_bonus_enabled=False,
        _metrics=defaultdict(lambda: defaultdict(list)),
        args=SimpleNamespace(use_bias_correction_kl=bias_correction, delta=None, steps_per_generation=1),
    )
    inputs = {
        "prompt_ids": torch.zeros(B, 2, dtype=torch.long), "prompt_mask": torch.ones(B, 2, dtype=torch.long),
        "completion_ids": torch.zeros(B, T, dtype=torch.long), "completion_mask": mask.long(),
        "advantages": adv, "old_per_token_logps": old, "ref_per_token_logps": ref,
        "num_items_in_batch": torch.tensor(float(num_items)),
    }
    loss = GRPOTrainer._compute_loss(stub, None, inputs)
    loss.backward()
    metrics = {k: v[-1] for k, v in stub._metrics["train"].items()}
    return loss, leaf.grad, metrics


@pytest.mark.parametrize("loss_type", ["grpo", "dapo", "dr_grpo", "bnpo"])
@pytest.mark.parametrize("beta,bias_correction", [(0.0, True), (0.04, True), (0.04, False)])
@pytest.mark.parametrize("eps_high", [0.2, 0.28])
def test_grpo_loss_types_match_trl(loss_type, beta, bias_correction, eps_high):
    logps, old, ref, adv, mask = _grpo_batch()
    # dapo divides by the real tokens of the whole accumulated batch: pretend it spans 3x this micro-batch
    num_items = 3 * float(mask.sum()) if loss_type == "dapo" else float(mask.sum())
    trl_loss, trl_grad, trl_metrics = _trl_grpo(logps, old, ref, adv, mask, loss_type=loss_type, beta=beta,
                                                bias_correction=bias_correction, eps_low=0.2, eps_high=eps_high,
                                                max_completion_length=10, num_items=num_items)
    leaf = logps.clone().requires_grad_()
    loss, stats = grpo_loss(leaf, old, adv[:, None], mask, loss_type=loss_type, clip_eps=0.2, clip_eps_high=eps_high,
                            ref_logprobs=ref, kl_coef=beta, kl_importance_correction=bias_correction,
                            max_completion_length=10, num_items=num_items)
    loss.backward()
    _close(loss.detach(), trl_loss.detach(), "loss")
    _close(leaf.grad, trl_grad, "grad")
    assert trl_grad.abs().sum() > 0
    for ours, theirs in [("clip_ratio/low_mean", "clip_ratio/low_mean"), ("clip_ratio/high_mean", "clip_ratio/high_mean"),
                         ("clip_ratio/region_mean", "clip_ratio/region_mean")] + ([("kl", "kl")] if beta else []):
        assert stats[ours] == pytest.approx(trl_metrics[theirs], abs=ATOL), ours
    assert trl_metrics["clip_ratio/region_mean"] > 0  # the case exercises the clip


def test_grpo_bias_correction_changes_the_gradient_not_the_value_on_policy():
    """On-policy (old == current) TRL's ratio is 1 in value, yet with it the KL gradient changes."""
    logps, _, ref, adv, mask = _grpo_batch(1)
    kw = dict(loss_type="bnpo", beta=0.1, eps_low=0.2, eps_high=0.2, max_completion_length=10,
              num_items=float(mask.sum()))
    l1, g1, _ = _trl_grpo(logps, logps, ref, adv, mask, bias_correction=True, **kw)
    l0, g0, _ = _trl_grpo(logps, logps, ref, adv, mask, bias_correction=False, **kw)
    assert l1.item() == pytest.approx(l0.item(), abs=1e-6)
    assert (g1 - g0).abs().max() > 1e-3


# ------------------------------------------------------------------------------------------------- KTO
class _KTOModel:
    """Returns fixed per-token log-probs: the mismatched-pair KL rows or the (leaf) completion rows."""

    def __init__(self, batch, leaf, kl_rows):
        self.batch, self.leaf, self.kl_rows = batch, leaf, kl_rows

    def __call__(self, input_ids=None, **kwargs):
        rows = self.kl_rows if input_ids is self.batch["KL_input_ids"] else self.leaf
        return SimpleNamespace(log_probs=rows, entropy=torch.zeros_like(rows), mean_logits=torch.zeros_like(rows))


def _kto_case(seed=0, B=7, L=6):
    g = torch.Generator().manual_seed(seed)
    per_token = torch.randn(B, L - 1, generator=g) - 2.0  # the policy's per-token log-probs of each example
    ref = per_token.sum(-1) + torch.randn(B, generator=g)
    labels = torch.tensor([1, 0, 1, 1, 0, 0, 1][:B])
    kl_rows = torch.randn(B, L - 1, generator=g) - 2.0
    ref_kl = kl_rows.sum(-1) - torch.rand(B, generator=g) * 2  # policy above ref on mismatched pairs: z0 > 0
    return per_token, ref, labels, kl_rows, ref_kl


@pytest.mark.parametrize("loss_type", ["kto", "apo_zero_unpaired"])
@pytest.mark.parametrize("weights", [(1.0, 1.0), (1.0, 1.33), (0.8, 1.0)])
def test_kto_matches_trl(loss_type, weights):
    from trl.trainer.kto_trainer import KTOTrainer

    per_token, ref, labels, kl_rows, ref_kl = _kto_case()
    B, L = per_token.shape[0], per_token.shape[1] + 1
    batch = {"input_ids": torch.zeros(B, L, dtype=torch.long), "attention_mask": torch.ones(B, L, dtype=torch.long),
             "completion_mask": torch.ones(B, L, dtype=torch.long),
             "KL_input_ids": torch.zeros(B, L, dtype=torch.long), "KL_attention_mask": torch.ones(B, L, dtype=torch.long),
             "KL_completion_mask": torch.ones(B, L, dtype=torch.long),
             "label": labels, "ref_logps": ref, "ref_KL_logps": ref_kl}
    leaf = per_token.clone().requires_grad_()
    stub = SimpleNamespace(model=SimpleNamespace(training=True), accelerator=_Accelerator(), calculate_KL=True,
                           precompute_ref_logps=True, loss_type=loss_type, beta=0.2, desirable_weight=weights[0],
                           undesirable_weight=weights[1], aux_loss_enabled=False, _total_train_tokens=0, _tp_size=1,
                           _metrics=defaultdict(lambda: defaultdict(list)))
    stub._compute_kl_logps = MethodType(KTOTrainer._compute_kl_logps, stub)
    trl_loss = KTOTrainer._compute_loss(stub, _KTOModel(batch, leaf, kl_rows), batch, return_outputs=False)
    trl_loss.backward()
    trl_metrics = {k: v[-1] for k, v in stub._metrics["train"].items()}

    ours_leaf = per_token.clone().requires_grad_()
    loss, stats = kto_loss(ours_leaf.sum(-1), ref, labels, 0.2, policy_kl_logps=kl_rows.sum(-1), ref_kl_logps=ref_kl,
                           desirable_weight=weights[0], undesirable_weight=weights[1], kind=loss_type)
    loss.backward()
    _close(loss.detach(), trl_loss.detach(), "loss")
    _close(ours_leaf.grad, leaf.grad, "grad")
    for k in ("kl", "rewards/chosen", "rewards/rejected", "rewards/margins", "logps/chosen", "logps/rejected"):
        assert stats[k] == pytest.approx(trl_metrics[k], abs=ATOL), k
    if loss_type == "kto":
        assert stats["kl"] > 0  # the reference point is live in this case


# ------------------------------------------------------------------------------------ CPO / SimPO / ORPO
def _pair_batch(seed=0, B=5, P=3, V=11):
    """Chosen/rejected sequences (prompt P tokens + response of varying length), right-padded to one length,
    TRL's layout: labels are -100 on the prompt and the padding."""
    g = torch.Generator().manual_seed(seed)
    resp = {"chosen": [3, 6, 1, 4, 5][:B], "rejected": [5, 2, 4, 6, 1][:B]}
    L = P + max(max(v) for v in resp.values())
    batch = {}
    for side, lens in resp.items():
        ids = torch.randint(1, V, (B, L), generator=g)
        att = torch.zeros(B, L, dtype=torch.long)
        labels = torch.full((B, L), -100, dtype=torch.long)
        for i, n in enumerate(lens):
            att[i, : P + n] = 1
            labels[i, P : P + n] = ids[i, P : P + n]
            ids[i, P + n :] = 0
        batch.update({f"{side}_input_ids": ids, f"{side}_attention_mask": att, f"{side}_labels": labels})
    logits = torch.randn(2 * B, L, V, generator=g) * 2
    return batch, logits


def _our_logps(logits, labels):
    """Summed response log-probs and token counts from logits, written out (the position-t logits predict t+1)."""
    lp = torch.log_softmax(logits[:, :-1], -1)
    tgt = labels[:, 1:]
    real = tgt != -100
    tok = lp.gather(-1, tgt.clamp(min=0).unsqueeze(-1)).squeeze(-1)
    return torch.where(real, tok, torch.zeros_like(tok)).sum(-1), real.sum(-1).float()


def _stub_pair_trainer(cls, logits_leaf, **attrs):
    stub = SimpleNamespace(is_encoder_decoder=False, pad_token_id=0, padding_value=0, accelerator=_Accelerator(),
                           aux_loss_enabled=False, **attrs)
    stub.concatenated_inputs = cls.concatenated_inputs
    stub.get_batch_logps = cls.get_batch_logps
    stub.concatenated_forward = MethodType(cls.concatenated_forward, stub)
    model = lambda *a, **k: SimpleNamespace(logits=logits_leaf)  # noqa: E731
    return stub, model


@pytest.mark.parametrize("loss_type", ["sigmoid", "hinge", "ipo", "simpo"])
@pytest.mark.parametrize("cpo_alpha", [0.0, 1.0])
@pytest.mark.parametrize("label_smoothing", [0.0, 0.15])
def test_cpo_and_simpo_match_trl(loss_type, cpo_alpha, label_smoothing):
    from trl.experimental.cpo.cpo_trainer import CPOTrainer

    if label_smoothing and loss_type in ("hinge", "ipo"):
        pytest.skip("TRL ignores label_smoothing for hinge and ipo; ours refuses it")
    batch, logits = _pair_batch()
    beta, gamma = (2.0, 0.8) if loss_type == "simpo" else (0.3, 0.5)
    leaf = logits.clone().requires_grad_()
    stub, model = _stub_pair_trainer(CPOTrainer, leaf, alpha=0.0, beta=beta, loss_type=loss_type, simpo_gamma=gamma,
                                     label_smoothing=label_smoothing, cpo_alpha=cpo_alpha)
    stub.cpo_loss = MethodType(CPOTrainer.cpo_loss, stub)
    trl_loss, trl_metrics = CPOTrainer.get_batch_loss_metrics(stub, model, batch)
    trl_loss.backward()

    ours_leaf = logits.clone().requires_grad_()
    labels = torch.cat([batch["chosen_labels"], batch["rejected_labels"]])
    logps, lengths = _our_logps(ours_leaf, labels)
    B = batch["chosen_labels"].shape[0]
    args = dict(chosen_lengths=lengths[:B], rejected_lengths=lengths[B:])
    if loss_type == "simpo" and cpo_alpha == 0.0:
        loss, stats = simpo_loss(logps[:B], logps[B:], lengths[:B], lengths[B:], beta, gamma, label_smoothing)
    else:
        loss, stats = cpo_loss(logps[:B], logps[B:], beta, loss_type, label_smoothing, gamma=gamma,
                               nll_coef=cpo_alpha, **args)
    loss.backward()
    _close(loss.detach(), trl_loss.detach(), "loss")
    _close(ours_leaf.grad, leaf.grad, "grad")
    for k in ("rewards/chosen", "rewards/rejected", "rewards/margins", "rewards/accuracies", "logps/chosen",
              "logps/rejected", "nll_loss"):
        assert stats[k] == pytest.approx(trl_metrics[k], abs=ATOL), k


@pytest.mark.parametrize("lam", [0.1, 1.0])
def test_orpo_matches_trl(lam):
    from trl.experimental.orpo.orpo_trainer import ORPOTrainer

    batch, logits = _pair_batch(seed=1)
    logits = logits / 4 + 1.5 * F.one_hot(torch.zeros(logits.shape[:2], dtype=torch.long), logits.shape[-1])
    leaf = logits.clone().requires_grad_()
    stub, model = _stub_pair_trainer(ORPOTrainer, leaf, beta=lam)
    stub.odds_ratio_loss = MethodType(ORPOTrainer.odds_ratio_loss, stub)
    trl_loss, trl_metrics = ORPOTrainer.get_batch_loss_metrics(stub, model, batch)
    trl_loss.backward()

    ours_leaf = logits.clone().requires_grad_()
    B = batch["chosen_labels"].shape[0]
    labels = torch.cat([batch["chosen_labels"], batch["rejected_labels"]])
    logps, lengths = _our_logps(ours_leaf, labels)
    # TRL's ORPO NLL runs over prompt AND response tokens of the chosen sequences: pass that NLL in
    ids, att = batch["chosen_input_ids"], batch["chosen_attention_mask"]
    full = torch.where(att == 1, ids, torch.full_like(ids, -100))
    chosen_nll = F.cross_entropy(ours_leaf[:B, :-1].reshape(-1, logits.shape[-1]), full[:, 1:].reshape(-1))
    loss, stats = orpo_loss(logps[:B], logps[B:], lengths[:B], lengths[B:], lam, chosen_nll=chosen_nll)
    loss.backward()
    _close(loss.detach(), trl_loss.detach(), "loss")
    _close(ours_leaf.grad, leaf.grad, "grad")
    for k in ("rewards/chosen", "rewards/rejected", "rewards/margins", "rewards/accuracies", "logps/chosen",
              "logps/rejected", "nll_loss", "log_odds_ratio", "log_odds_chosen"):
        assert stats[k] == pytest.approx(trl_metrics[k], abs=ATOL), k
