"""The PPO update: epochs x shuffled minibatches x micro-batches, generic over an ``evaluate`` callable.

The same function trains a CartPole actor-critic, an RLHF policy with a value head, and the
critic-free GRPO/RLOO/REINFORCE variants: it knows nothing of language models or environments,
only of a dict of tensors and a callable that re-evaluates a minibatch under the current policy.

Schulman et al. 2017 (PPO), Algorithm 1 with the loss of eq. 9: for each of K epochs and each minibatch, compute
``r = pi / pi_old``, the clipped surrogate, the value regression and the entropy bonus, then one
gradient step.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping
from typing import Literal

import torch

from rl_core.losses import (
    GRPO_LOSS_TYPES,
    _ratio_stats,
    entropy_loss,
    grpo_loss,
    policy_gradient_loss,
    ppo_clip_loss,
    ppo_kl_penalty_loss,
    value_loss,
)
from rl_core.kl import kl_loss_terms
from rl_core.masked import explained_variance, masked_mean, masked_whiten

__all__ = ["ppo_update"]

LossKind = Literal["clip", "kl_penalty", "pg"]
Evaluate = Callable[
    [dict[str, torch.Tensor]],
    tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None],
]


def _align(x: torch.Tensor | None, ref: torch.Tensor) -> torch.Tensor | None:
    """Append trailing singleton dims so a per-sample ``[N]`` tensor broadcasts against ``[N, T]``."""
    if x is None:
        return None
    while x.dim() < ref.dim():
        x = x.unsqueeze(-1)
    return x


def _index(batch: Mapping[str, torch.Tensor], idx: torch.Tensor) -> dict[str, torch.Tensor]:
    on_device: dict[torch.device, torch.Tensor] = {}
    out = {}
    for key, value in batch.items():
        if value.device not in on_device:
            on_device[value.device] = idx.to(value.device)
        out[key] = value[on_device[value.device]]
    return out


def ppo_update(
    evaluate: Evaluate,
    batch: Mapping[str, torch.Tensor],
    optimizer: torch.optim.Optimizer,
    params: Iterable[torch.nn.Parameter],
    *,
    n_epochs: int,
    minibatch_size: int,
    clip_eps: float = 0.2,
    vf_coef: float = 0.5,
    ent_coef: float = 0.0,
    max_grad_norm: float | None = 0.5,
    value_clip_eps: float | None = None,
    target_kl: float | None = None,
    loss_kind: LossKind = "clip",
    old_kl_coef: float = 0.0,
    ref_kl_coef: float = 0.0,
    ref_kl_importance_correction: bool = True,
    loss_aggregation: str = "dapo",
    clip_eps_high: float | None = None,
    max_completion_length: int | None = None,
    normalize_advantages: bool = False,
    micro_batch_size: int | None = None,
    lr: float | None = None,
    generator: torch.Generator | None = None,
    backward: Callable[[torch.Tensor], None] | None = None,
    clip_grad_norm: Callable[[list[torch.nn.Parameter], float], torch.Tensor | float] | None = None,
    reduce_stat: Callable[[float], float] | None = None,
    reduce_count: Callable[[float], float] | None = None,
) -> dict[str, float]:
    """Run ``n_epochs`` of minibatch gradient steps on a rollout batch; return mean diagnostics.

    Args:
        evaluate: ``evaluate(minibatch) -> (logprobs, entropy, values)``. ``minibatch`` is a dict
            with every key of ``batch`` indexed to the minibatch's rows (raw: advantages are not
            normalised there). ``logprobs`` must have ``old_logprobs``' shape; ``entropy`` and
            ``values`` that shape too, or ``None`` (no entropy term / no critic, e.g. GRPO, RLOO).
        batch: dict of tensors sharing dim 0 (N rows). Required ``"old_logprobs"`` (``[N]`` or
            ``[N, T]``) and ``"advantages"`` (same, or ``[N]`` per-row for ``[N, T]`` logprobs);
            optional ``"returns"`` (needed when ``evaluate`` returns values), ``"old_values"``
            (needed for ``value_clip_eps``; with ``"returns"`` also gives ``explained_variance``),
            ``"mask"`` (``[N]`` or ``[N, T]``, 1 on real steps). Other keys reach ``evaluate`` only.
        optimizer: stepped once per minibatch; ``zero_grad`` is called before each minibatch.
        params: the parameters whose global grad norm is clipped (and reported).
        n_epochs, minibatch_size: passes over the batch, and rows per minibatch (the last minibatch
            of an epoch may be smaller). Rows are shuffled each epoch with
            ``torch.randperm(N, generator=generator)``.
        clip_eps: PPO ratio clip (``loss_kind="clip"``); also defines ``clipfrac``.
        vf_coef, ent_coef: total loss = policy + ``vf_coef`` * value + ``ent_coef`` * entropy_loss,
            where entropy_loss = -mean entropy.
        max_grad_norm: global L2 grad-norm clip before each step; ``None`` = no clipping (the norm is
            still measured).
        value_clip_eps: clip the value prediction around ``old_values`` (see ``value_loss``).
        target_kl: early stop. When not ``None`` and a minibatch's ``approx_kl`` (k3 estimate of
            KL(pi_old || pi), measured on that minibatch before its step) exceeds
            ``1.5 * target_kl``, that minibatch's gradients are discarded and the whole update
            stops, before the step (Stable-Baselines3's rule).
        loss_kind: ``"clip"`` (:func:`ppo_clip_loss`), ``"kl_penalty"`` (:func:`ppo_kl_penalty_loss`
            with ``old_kl_coef``) or ``"pg"`` (:func:`policy_gradient_loss`: REINFORCE/A2C, usually
            ``n_epochs=1`` and ``minibatch_size=N``).
        old_kl_coef: coefficient of the penalty on KL(pi_old || pi), the KL to the policy that collected the
            batch, for ``"kl_penalty"`` (Schulman et al. 2017, eq. 8; adapt with ``ppo_penalty_coef_update``).
            Not the KL to a frozen reference: that is ``ref_kl_coef``.
        ref_kl_coef: GRPO's KL-to-reference penalty in the loss (Shao et al. 2024, eq. 3; TRL's ``beta``):
            adds ``ref_kl_coef`` times the token mean of :func:`rl_core.kl.kl_loss_terms` (k3 of
            KL(pi || ref)), reported as ``ref_kl``. 0 = off (no ``ref_logprobs`` needed).
        ref_kl_importance_correction: multiply that k3 by ``pi / pi_old`` (TRL 1.20's
            ``use_bias_correction_kl``, its default): plain k3 in a loss has the gradient of the FORWARD
            KL(ref || pi); with the ratio the expected gradient is that of KL(pi || ref), on- and
            off-policy (docs/kl.md).
        loss_aggregation: how a minibatch's per-token clipped loss (``loss_kind="clip"``) becomes one
            number, TRL's GRPO ``loss_type`` (:func:`rl_core.losses.aggregate_token_loss`), the optimizer
            step spanning one minibatch: ``dapo`` (default) -- sum over the minibatch's real tokens / their
            count, whatever the micro-batching; ``bnpo`` -- each micro-batch's own token mean, micro-batches
            weighted equally; ``grpo`` -- the mean over sequences of each sequence's token mean; ``dr_grpo``
            -- the sum / (rows * ``max_completion_length``). Value and entropy terms stay token means.
        clip_eps_high: upper ratio clip ``1 + clip_eps_high`` (DAPO's clip-higher); ``None`` = ``clip_eps``.
            With it, or with an aggregation other than ``dapo``, the policy loss is
            :func:`rl_core.losses.grpo_loss` (the KL term joins the per-token loss before aggregating).
        max_completion_length: the ``dr_grpo`` constant.
        normalize_advantages: whiten advantages per minibatch (masked, over real elements).
        micro_batch_size: split each minibatch into micro-batches of this many rows, backward each
            (gradient accumulation) and step once. Each micro-batch's loss (a masked mean over its own
            real elements) is scaled by its share of the minibatch's real elements, so the summed
            gradient equals that of the whole minibatch. With DDP, pass a ``backward`` that skips
            gradient sync on all but the last micro-batch if that matters to you.
        lr: if given, set on every optimizer param group at the start (the caller anneals it).
        generator: RNG for the shuffles.
        backward: ``backward(loss)``; default ``loss.backward()`` (pass ``accelerator.backward``).
        clip_grad_norm: ``clip_grad_norm(params, max_norm) -> total_norm``; default
            ``torch.nn.utils.clip_grad_norm_`` (pass ``accelerator.clip_grad_norm_``, or the cheaper
            :func:`rl_core.infra.guard.clip_grad_norm_` as ``rlhf control`` does).
        reduce_stat: ``reduce_stat(x) -> mean of x over data-parallel workers``; applied to each
            minibatch's ``approx_kl`` before the target-KL test, so that every worker stops at the same
            minibatch (a worker that stopped alone would leave the others waiting in the gradient
            all-reduce). Default: the local value (one worker).
        reduce_count: ``reduce_count(x) -> mean of x over data-parallel workers``, applied to each minibatch's
            number of real elements for the ``dapo`` aggregation: a micro-batch's weight is its count over that
            mean, so that after the workers' gradient average (DDP's all-reduce, FSDP's reduce-scatter) the step
            is the mean over every real element of the global minibatch -- what one worker on all of it computes
            -- rather than the mean of per-worker means. Default: the local count (one worker).

    Returns:
        Means over the performed minibatches (those that took an optimizer step):
        ``policy_loss``, ``approx_kl``, ``ratio``, ``loss`` (total), ``grad_norm`` (pre-clip);
        ``clipfrac`` (only for ``loss_kind="clip"``); ``value_loss`` (only when ``evaluate``
        returns values) and ``value_clipfrac`` (with ``value_clip_eps``); ``entropy`` (only when it
        returns entropy). Plus ``explained_variance`` of ``old_values`` vs ``returns`` computed once
        before any update (only if both are in ``batch``), ``n_minibatches`` (steps taken) and
        ``early_stopped`` (0.0/1.0). If the very first minibatch triggers the early stop, the
        means are that minibatch's diagnostics, with ``n_minibatches = 0`` and ``grad_norm = 0.0``.

    Naive structure (what the code does, micro-batching aside)::

        for epoch in range(n_epochs):
            for idx in shuffled minibatches:
                logprobs, entropy, values = evaluate(batch[idx])
                loss = policy(logprobs, old_logprobs, A) + vf_coef * value(values, returns)
                       - ent_coef * mean(entropy)
                if target_kl is not None and approx_kl > 1.5 * target_kl: stop
                loss.backward(); clip grads; optimizer.step()
    """
    # ---- 0. validate
    if loss_kind not in ("clip", "kl_penalty", "pg"):
        raise ValueError(f"loss_kind must be 'clip', 'kl_penalty' or 'pg', got {loss_kind!r}")
    for key in ("old_logprobs", "advantages"):
        if key not in batch:
            raise KeyError(f"batch needs {key!r}; it has {sorted(batch)}")
    if n_epochs < 1 or minibatch_size < 1:
        raise ValueError("n_epochs and minibatch_size must be >= 1")
    if micro_batch_size is not None and micro_batch_size < 1:
        raise ValueError("micro_batch_size must be >= 1 or None")
    n = batch["old_logprobs"].shape[0]
    for key, value in batch.items():
        if not isinstance(value, torch.Tensor) or value.dim() == 0 or value.shape[0] != n:
            raise ValueError(f"batch[{key!r}] must be a tensor with dim 0 of size {n}")
    if value_clip_eps is not None and "old_values" not in batch:
        raise ValueError("value_clip_eps needs batch['old_values']")
    if ref_kl_coef and "ref_logprobs" not in batch:
        raise KeyError("ref_kl_coef needs batch['ref_logprobs']")
    if loss_aggregation not in GRPO_LOSS_TYPES:
        raise ValueError(f"loss_aggregation must be one of {'|'.join(GRPO_LOSS_TYPES)}, got {loss_aggregation!r}")
    if loss_aggregation == "dr_grpo" and not max_completion_length:
        raise ValueError("loss_aggregation='dr_grpo' needs max_completion_length")
    params = list(params)
    backward = backward if backward is not None else (lambda loss: loss.backward())
    clip_grad_norm = clip_grad_norm if clip_grad_norm is not None else torch.nn.utils.clip_grad_norm_
    max_norm = math.inf if max_grad_norm is None else float(max_grad_norm)
    if lr is not None:
        for group in optimizer.param_groups:
            group["lr"] = lr

    # ---- 1. diagnostics of the rollout's critic, before any update
    out: dict[str, float] = {}
    if "old_values" in batch and "returns" in batch:
        ev_mask = _align(batch.get("mask"), batch["returns"])
        out["explained_variance"] = explained_variance(batch["old_values"], batch["returns"], ev_mask)

    # ---- 2. epochs x minibatches x micro-batches
    performed: list[dict[str, float]] = []
    stopped: dict[str, float] | None = None
    micro = micro_batch_size or minibatch_size
    for _epoch in range(n_epochs):
        perm = torch.randperm(n, generator=generator, device=generator.device if generator else "cpu")
        for start in range(0, n, minibatch_size):
            mb = _index(batch, perm[start : start + minibatch_size])
            old_logprobs = mb["old_logprobs"]
            mask = _align(mb.get("mask"), old_logprobs)
            advantages = _align(mb["advantages"], old_logprobs)
            if normalize_advantages:
                advantages = masked_whiten(advantages, mask)
            # Real elements per row; a micro-batch's loss weight is its share of the minibatch's.
            if mask is None:
                counts = torch.full((old_logprobs.shape[0],), old_logprobs[0].numel(), dtype=torch.float64)
            else:
                keep = torch.broadcast_to(mask != 0, old_logprobs.shape)
                counts = keep.reshape(keep.shape[0], -1).sum(dim=1).to(torch.float64).cpu()
            total_count = float(counts.sum()) if reduce_count is None else float(reduce_count(float(counts.sum())))
            total_count = max(total_count, 1.0)
            rows = old_logprobs.shape[0]
            n_micro = -(-rows // micro)

            optimizer.zero_grad(set_to_none=True)
            acc: dict[str, float] = {}
            for m0 in range(0, old_logprobs.shape[0], micro):
                sl = slice(m0, m0 + micro)
                # Each micro-batch's share of the minibatch's loss, so that the summed gradient is the
                # aggregation's over the whole minibatch: by real tokens (dapo), by rows (grpo, dr_grpo:
                # each micro loss averages over its own rows), or equal (bnpo).
                if loss_aggregation == "dapo":
                    weight = float(counts[sl].sum()) / total_count
                elif loss_aggregation == "bnpo":
                    weight = 1.0 / n_micro
                else:
                    weight = len(range(rows)[sl]) / rows
                stats = _micro_step(
                    evaluate,
                    {k: v[sl] for k, v in mb.items()},
                    advantages[sl],
                    None if mask is None else mask[sl],
                    weight,
                    backward,
                    loss_kind=loss_kind,
                    clip_eps=clip_eps,
                    old_kl_coef=old_kl_coef,
                    ref_kl_coef=ref_kl_coef,
                    ref_kl_importance_correction=ref_kl_importance_correction,
                    loss_aggregation=loss_aggregation,
                    clip_eps_high=clip_eps_high,
                    max_completion_length=max_completion_length,
                    vf_coef=vf_coef,
                    ent_coef=ent_coef,
                    value_clip_eps=value_clip_eps,
                )
                for k, v in stats.items():
                    acc[k] = acc.get(k, 0.0) + weight * v

            # SB3's target-KL rule: stop before stepping on a minibatch that drifted too far.
            if target_kl is not None and (acc["approx_kl"] if reduce_stat is None
                                          else reduce_stat(acc["approx_kl"])) > 1.5 * target_kl:
                optimizer.zero_grad(set_to_none=True)
                stopped = acc
                break
            grad_norm = clip_grad_norm(params, max_norm)
            optimizer.step()
            acc["grad_norm"] = float("nan") if grad_norm is None else float(grad_norm)
            performed.append(acc)
        if stopped is not None:
            break

    # ---- 3. means over performed minibatches
    if performed:
        for key in performed[0]:
            out[key] = sum(s[key] for s in performed) / len(performed)
    elif stopped is not None:
        out.update(stopped)
        out["grad_norm"] = 0.0
    out["n_minibatches"] = float(len(performed))
    out["early_stopped"] = 1.0 if stopped is not None else 0.0
    return out


def _micro_step(
    evaluate: Evaluate,
    micro: dict[str, torch.Tensor],
    advantages: torch.Tensor,
    mask: torch.Tensor | None,
    weight: float,
    backward: Callable[[torch.Tensor], None],
    *,
    loss_kind: str,
    clip_eps: float,
    old_kl_coef: float,
    ref_kl_coef: float,
    ref_kl_importance_correction: bool,
    loss_aggregation: str,
    clip_eps_high: float | None,
    max_completion_length: int | None,
    vf_coef: float,
    ent_coef: float,
    value_clip_eps: float | None,
) -> dict[str, float]:
    """Forward one micro-batch, backward ``weight * total_loss``, return its (unweighted) stats."""
    old_logprobs = micro["old_logprobs"]
    logprobs, entropy, values = evaluate(micro)
    for name, x in (("logprobs", logprobs), ("entropy", entropy), ("values", values)):
        if x is not None and x.shape != old_logprobs.shape:
            raise ValueError(
                f"evaluate returned {name} of shape {tuple(x.shape)}; expected old_logprobs' "
                f"shape {tuple(old_logprobs.shape)}"
            )

    ref_kl_used = False
    if loss_kind == "clip" and (loss_aggregation != "dapo" or clip_eps_high is not None):
        # GRPO-style: the KL term joins the per-token loss before the aggregation, as in TRL.
        loss, stats = grpo_loss(
            logprobs, old_logprobs, advantages, mask, loss_type=loss_aggregation, clip_eps=clip_eps,
            clip_eps_high=clip_eps_high, ref_logprobs=micro.get("ref_logprobs") if ref_kl_coef else None,
            kl_coef=ref_kl_coef, kl_importance_correction=ref_kl_importance_correction,
            max_completion_length=max_completion_length,
        )
        if ref_kl_coef:
            stats["ref_kl"] = stats.pop("kl")
        ref_kl_used = True
    elif loss_kind == "clip":
        loss, stats = ppo_clip_loss(logprobs, old_logprobs, advantages, clip_eps, mask)
    elif loss_kind == "kl_penalty":
        loss, stats = ppo_kl_penalty_loss(logprobs, old_logprobs, advantages, old_kl_coef, mask)
    else:
        loss, stats = policy_gradient_loss(logprobs, advantages, mask)
        stats.update(_ratio_stats(logprobs, old_logprobs, mask))

    if ref_kl_coef and not ref_kl_used:
        ref_kl = masked_mean(
            kl_loss_terms(logprobs, micro["ref_logprobs"], "k3", old_logprobs=old_logprobs,
                          importance_correction=ref_kl_importance_correction),
            mask,
        )
        loss = loss + ref_kl_coef * ref_kl
        stats["ref_kl"] = float(ref_kl.detach())

    if values is not None:
        if "returns" not in micro:
            raise KeyError("evaluate returned values but batch has no 'returns'")
        returns = _align(micro["returns"], values)
        old_values = _align(micro.get("old_values"), values)
        v_loss, v_stats = value_loss(values, returns, old_values, value_clip_eps, mask)
        loss = loss + vf_coef * v_loss
        stats.update(v_stats)
    if entropy is not None:
        e_loss, e_stats = entropy_loss(entropy, mask)
        if ent_coef != 0.0:
            loss = loss + ent_coef * e_loss
        stats.update(e_stats)

    stats["loss"] = float(loss.detach())
    backward(loss * weight)
    return stats
