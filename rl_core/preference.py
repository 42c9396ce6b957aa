"""Preference losses: learning from pairs (chosen preferred to rejected).

Every function is pure and returns ``(loss, stats)``: ``loss`` a 0-d tensor to minimise, ``stats`` a dict
of detached python floats with fixed names. Shapes: per-pair tensors are ``[B]`` (one entry per pair).

* :func:`bradley_terry_loss` -- reward modelling: fit a scalar reward r so that
  ``P(chosen > rejected) = sigmoid(r_chosen - r_rejected)`` (Bradley and Terry 1952; Christiano et al. 2017, eq. 1).
* :func:`dpo_loss` -- the DPO family on policy / reference log-probs (``beta`` is DPO's inverse
  temperature and is used by the DPO family only).
* :func:`cpo_loss`, :func:`simpo_loss`, :func:`orpo_loss` -- reference-free pair losses (CPO, SimPO,
  ORPO): no reference model is needed, so a trainer loads one model instead of two.
* :func:`kto_loss` -- KTO on UNPAIRED examples labelled desirable / undesirable.

Stats names follow TRL's RewardTrainer: ``accuracy``, ``margin``, ``mean_reward``, ``min_reward``,
``max_reward``; plus ``loss``, ``bt_loss`` (the Bradley-Terry term alone), ``center_loss`` (the centring
term before its coefficient), ``chosen_reward`` and ``rejected_reward`` (means).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

__all__ = ["bradley_terry_loss", "preference_accuracy"]


def _f(x: torch.Tensor) -> float:
    return float(x.detach())


def _check_pair(a: torch.Tensor, b: torch.Tensor, a_name: str, b_name: str) -> None:
    if a.shape != b.shape or a.dim() != 1:
        raise ValueError(f"{a_name} {tuple(a.shape)} and {b_name} {tuple(b.shape)} must both be [B]")


def _lengths(h: torch.Tensor, chosen_lengths, rejected_lengths) -> tuple[torch.Tensor, torch.Tensor]:
    if chosen_lengths is None or rejected_lengths is None:
        raise ValueError("this loss is length-normalised: pass chosen_lengths and rejected_lengths ([B] tokens)")
    n_c = chosen_lengths.detach().to(h.dtype).clamp(min=1.0)
    n_r = rejected_lengths.detach().to(h.dtype).clamp(min=1.0)
    _check_pair(h, n_c, "logps", "chosen_lengths")
    _check_pair(h, n_r, "logps", "rejected_lengths")
    return n_c, n_r


def _pair_stats(loss, chosen_rewards, rejected_rewards, chosen_logps, rejected_logps) -> dict[str, float]:
    with torch.no_grad():
        cr, rr = chosen_rewards.detach(), rejected_rewards.detach()
        return {
            "loss": _f(loss),
            "rewards/chosen": _f(cr.mean()),
            "rewards/rejected": _f(rr.mean()),
            "rewards/margins": _f((cr - rr).mean()),
            "rewards/accuracies": _f((cr > rr).to(cr.dtype).mean()),
            "logps/chosen": _f(chosen_logps.detach().mean()),
            "logps/rejected": _f(rejected_logps.detach().mean()),
        }


def preference_accuracy(chosen_rewards: torch.Tensor, rejected_rewards: torch.Tensor) -> float:
    """Fraction of pairs ranked right, ``mean(r_chosen > r_rejected)``; a tie counts as wrong (as in TRL).

    Naive loop::

        sum(1 for c, r in zip(chosen, rejected) if c > r) / len(chosen)
    """
    _check_pair(chosen_rewards, rejected_rewards, "chosen_rewards", "rejected_rewards")
    with torch.no_grad():
        return _f((chosen_rewards > rejected_rewards).float().mean())


def bradley_terry_loss(
    chosen_rewards: torch.Tensor,
    rejected_rewards: torch.Tensor,
    margin: torch.Tensor | float | None = None,
    center_coef: float = 0.0,
) -> tuple[torch.Tensor, dict[str, float]]:
    """Bradley-Terry negative log-likelihood of the preferences, with optional margin and centring.

    ``loss = mean_i[-log sigmoid(r_c,i - r_r,i - m_i)] + center_coef * mean_i[(r_c,i + r_r,i)^2]``

    * ``chosen_rewards``, ``rejected_rewards``: ``[B]`` scalar rewards of the two responses of each pair.
    * ``margin``: ``[B]`` or a float, the required gap m_i (Llama 2's margin loss, Touvron et al. 2023);
      ``None`` is 0.
    * ``center_coef``: weight of the reward-centring regulariser (Eisenstein et al. 2023), which pins the
      otherwise free additive constant of a Bradley-Terry reward so scores stay near 0.

    ``-log sigmoid(x)`` is computed as ``softplus(-x)`` (``F.logsigmoid``), which stays finite for any x.

    Naive form (python floats)::

        bt = sum(math.log(1 + math.exp(-(c - r - m))) for c, r, m in pairs) / B
        center = sum((c + r) ** 2 for c, r, _ in pairs) / B
        loss = bt + center_coef * center

    Stats: ``loss``, ``bt_loss``, ``center_loss``, ``accuracy`` (mean of r_c > r_r), ``margin`` (mean of
    r_c - r_r), ``chosen_reward``, ``rejected_reward``, ``mean_reward`` / ``min_reward`` / ``max_reward``
    over all 2B rewards.
    """
    _check_pair(chosen_rewards, rejected_rewards, "chosen_rewards", "rejected_rewards")
    if center_coef < 0:
        raise ValueError(f"center_coef must be >= 0, got {center_coef}")
    diff = chosen_rewards - rejected_rewards
    logits = diff
    if margin is not None:
        if isinstance(margin, torch.Tensor):
            margin = margin.detach().to(diff.dtype)
            if margin.dim() > 0:
                _check_pair(diff, margin, "rewards", "margin")
        logits = diff - margin
    bt = -F.logsigmoid(logits).mean()
    center = ((chosen_rewards + rejected_rewards) ** 2).mean()
    loss = bt + center_coef * center if center_coef else bt
    with torch.no_grad():
        every = torch.cat([chosen_rewards.detach(), rejected_rewards.detach()])
        stats = {
            "loss": _f(loss),
            "bt_loss": _f(bt),
            "center_loss": _f(center),
            "accuracy": _f((diff > 0).float().mean()),
            "margin": _f(diff.mean()),
            "chosen_reward": _f(chosen_rewards.mean()),
            "rejected_reward": _f(rejected_rewards.mean()),
            "mean_reward": _f(every.mean()),
            "min_reward": _f(every.min()),
            "max_reward": _f(every.max()),
        }
    return loss, stats


# ----------------------------------------------------------------------------------------------- DPO
def _margin_losses(d: torch.Tensor, kind: str, beta: float, label_smoothing: float = 0.0,
                   gamma: float = 0.0) -> torch.Tensor:
    """Per-pair losses ``[B]`` of a preference margin ``d`` ``[B]`` (DPO's log-ratio difference, or CPO/SimPO's
    log-prob difference): the one place the margin-to-loss rules live.

    * sigmoid-like (``sigmoid``, ``cdpo``, ``simpo``): ``-(1 - eps) log sigmoid(z) - eps log sigmoid(-z)`` with
      ``z = beta d - gamma`` (``eps = 0``: plain ``-log sigmoid(z)``);
    * ``hinge``: ``relu(1 - beta d)``;  * ``ipo``: ``(d - 1 / (2 beta))^2``.
    """
    if kind == "hinge":
        return torch.relu(1.0 - beta * d)
    if kind == "ipo":
        return (d - 1.0 / (2.0 * beta)) ** 2
    z = beta * d - gamma if gamma else beta * d
    if not label_smoothing:
        return -F.logsigmoid(z)
    return -(1.0 - label_smoothing) * F.logsigmoid(z) - label_smoothing * F.logsigmoid(-z)


__all__ += ["dpo_loss", "DPO_KINDS"]

DPO_KINDS = ("sigmoid", "ipo", "cdpo", "hinge")


def _response_nll(chosen_logps: torch.Tensor, chosen_lengths: torch.Tensor) -> torch.Tensor:
    """Token-level mean NLL of the chosen responses, ``-sum_i logp_i / sum_i n_i`` (the SFT term)."""
    return -chosen_logps.sum() / chosen_lengths.detach().to(chosen_logps.dtype).clamp(min=1.0).sum().clamp(min=1.0)


def dpo_loss(
    policy_chosen_logps: torch.Tensor,
    policy_rejected_logps: torch.Tensor,
    ref_chosen_logps: torch.Tensor,
    ref_rejected_logps: torch.Tensor,
    beta: float,
    kind: str = "sigmoid",
    label_smoothing: float = 0.0,
    *,
    chosen_lengths: torch.Tensor | None = None,
    rejected_lengths: torch.Tensor | None = None,
    sft_weight: float = 0.0,
) -> tuple[torch.Tensor, dict[str, float]]:
    """The DPO family of losses on sequence log-probs (Rafailov et al. 2023, eq. 7).

    Inputs are ``[B]``: ``log pi(y|x)`` summed over the response tokens (``rlhf.sequence.summed_logprobs``)
    of the chosen and rejected response of each pair, under the policy and under the frozen reference.
    The reference log-probs are constants (detached here). With the implicit reward
    ``r(x, y) = beta * (log pi(y|x) - log pi_ref(y|x))`` and the log-ratio difference

        ``h = (pi_c - ref_c) - (pi_r - ref_r)``

    the per-pair losses are, exactly as TRL 1.20's ``DPOTrainer`` defines its ``loss_type`` of that name:

    * ``sigmoid``: ``-log sigmoid(beta * h)`` (DPO, eq. 7). TRL 1.20's sigmoid ignores
      ``label_smoothing``; here a non-zero value is refused rather than silently ignored: use ``cdpo``.
    * ``cdpo``: conservative DPO (Mitchell 2023), the sigmoid loss against labels flipped with probability
      ``eps = label_smoothing``: ``-(1 - eps) log sigmoid(beta h) - eps log sigmoid(-beta h)``. This is
      TRL's historical ``sigmoid`` with ``label_smoothing`` (TRL 1.20 keeps the same expression in its
      ``aot`` loss, which for a batch of one pair is exactly cDPO). ``eps = 0`` is ``sigmoid``.
    * ``ipo``: ``(h_avg - 1 / (2 beta))^2`` (Azar et al. 2023, eq. 17, ``beta`` playing tau). Like TRL,
      each log-ratio is first divided by its response length (tokens): ``h_avg = (pi_c - ref_c) / n_c -
      (pi_r - ref_r) / n_r``, which keeps ``beta`` meaningful across lengths (TRL confirmed it with the
      IPO authors). Pass ``chosen_lengths`` / ``rejected_lengths`` ``[B]`` (clamped to >= 1) to get it;
      without them the sums are used as given (the paper's unnormalised form).
    * ``hinge``: ``relu(1 - beta * h)`` (SLiC, Zhao et al. 2023).

    The loss is the mean over pairs. With policy == reference, ``h = 0`` and the sigmoid loss is ``ln 2``.

    ``sft_weight`` > 0 adds ``sft_weight`` times the chosen responses' negative log-likelihood, averaged over
    their tokens in the batch (``-sum_i pc_i / sum_i nc_i``; needs ``chosen_lengths``): RPO (Pang et al. 2024,
    "Iterative Reasoning Preference Optimization", eq. 1), which is TRL 1.20's ``loss_type=["sigmoid", "sft"]``
    with ``loss_weights=[1, sft_weight]``. The DPO term alone can lower the likelihood of the chosen response
    too, as long as the rejected one falls faster, moving mass to responses neither side shows; the NLL term
    holds the chosen ones up. Its value is reported as ``nll_loss``.

    Naive form (python floats), per pair::

        h = (pc - rc) - (pr - rr)
        sigmoid: math.log(1 + math.exp(-beta * h))
        cdpo:    (1 - eps) * math.log(1 + math.exp(-beta * h)) + eps * math.log(1 + math.exp(beta * h))
        ipo:     ((pc - rc) / nc - (pr - rr) / nr - 1 / (2 * beta)) ** 2
        hinge:   max(0.0, 1 - beta * h)

    Stats, with TRL's names (means over pairs): ``loss``; ``rewards/chosen`` = mean ``beta (pi_c - ref_c)``,
    ``rewards/rejected``, ``rewards/margins`` = mean of their difference, ``rewards/accuracies`` = fraction
    with chosen reward > rejected reward (a tie counts as wrong); ``logps/chosen``, ``logps/rejected`` = the
    policy's mean summed log-probs. (For ``ipo`` the rewards are reported on the summed log-ratios, as TRL
    does.)
    """
    _check_pair(policy_chosen_logps, policy_rejected_logps, "policy_chosen_logps", "policy_rejected_logps")
    _check_pair(policy_chosen_logps, ref_chosen_logps, "policy_chosen_logps", "ref_chosen_logps")
    _check_pair(policy_rejected_logps, ref_rejected_logps, "policy_rejected_logps", "ref_rejected_logps")
    if kind not in DPO_KINDS:
        raise ValueError(f"kind must be one of {'|'.join(DPO_KINDS)}, got {kind!r}")
    if not beta > 0:
        raise ValueError(f"beta must be > 0, got {beta}")
    if kind == "cdpo":
        if not 0.0 <= label_smoothing < 0.5:
            raise ValueError(f"label_smoothing must be in [0, 0.5) for cdpo, got {label_smoothing}")
    elif label_smoothing != 0.0:
        raise ValueError(f"label_smoothing applies to kind='cdpo' only (got {label_smoothing} with kind={kind!r})")
    if not sft_weight >= 0:
        raise ValueError(f"sft_weight must be >= 0, got {sft_weight}")
    if sft_weight > 0 and chosen_lengths is None:
        raise ValueError("sft_weight > 0 needs chosen_lengths (the NLL is a mean over the chosen tokens)")

    chosen_logratios = policy_chosen_logps - ref_chosen_logps.detach()
    rejected_logratios = policy_rejected_logps - ref_rejected_logps.detach()
    h = chosen_logratios - rejected_logratios
    if kind == "ipo":
        if (chosen_lengths is None) != (rejected_lengths is None):
            raise ValueError("pass both chosen_lengths and rejected_lengths, or neither")
        if chosen_lengths is not None:
            n_c, n_r = _lengths(h, chosen_lengths, rejected_lengths)
            h = chosen_logratios / n_c - rejected_logratios / n_r
    loss = _margin_losses(h, kind, beta, label_smoothing).mean()
    nll = _response_nll(policy_chosen_logps, chosen_lengths) if sft_weight > 0 else None
    if nll is not None:
        loss = loss + sft_weight * nll

    stats = _pair_stats(loss, beta * chosen_logratios, beta * rejected_logratios, policy_chosen_logps,
                        policy_rejected_logps)
    if nll is not None:
        stats["nll_loss"] = _f(nll)
    return loss, stats


# ------------------------------------------------------------------------------- reference-free pairs
__all__ += ["cpo_loss", "simpo_loss", "orpo_loss", "CPO_KINDS"]

CPO_KINDS = ("sigmoid", "hinge", "ipo", "simpo")


def cpo_loss(
    policy_chosen_logps: torch.Tensor,
    policy_rejected_logps: torch.Tensor,
    beta: float,
    kind: str = "sigmoid",
    label_smoothing: float = 0.0,
    *,
    chosen_lengths: torch.Tensor | None = None,
    rejected_lengths: torch.Tensor | None = None,
    gamma: float = 0.5,
    nll_coef: float = 1.0,
    chosen_nll: torch.Tensor | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """Reference-free preference losses: CPO (Xu et al. 2024) and SimPO (Meng et al. 2024).

    No reference model: the implicit reward is the policy's own log-likelihood, ``r = beta * log pi(y|x)``
    (CPO, eq. 3, the DPO loss with a uniform reference), or its per-token average for ``ipo`` and
    ``simpo``. Inputs ``[B]``: summed response log-probs (``rlhf.sequence.summed_logprobs``);
    ``chosen_lengths`` / ``rejected_lengths`` ``[B]`` response tokens (clamped to >= 1), needed by the
    length-normalised kinds. With ``d = lc - lr`` (``lc = log pi(y_c|x)``, or ``lc / n_c`` when normalised):

    * ``sigmoid``: ``-(1 - eps) log sigmoid(beta d) - eps log sigmoid(-beta d)`` (CPO eq. 3; ``eps`` =
      ``label_smoothing``, conservative labels as in cDPO);
    * ``hinge``: ``relu(1 - beta d)``;  ``ipo``: ``(d - 1 / (2 beta))^2`` on averaged log-probs;
    * ``simpo``: ``-(1 - eps) log sigmoid(beta d - gamma) - eps log sigmoid(-(beta d - gamma))`` on
      averaged log-probs (SimPO eq. 6: length-normalised reward with target margin ``gamma``).

    ``loss = mean(losses) + nll_coef * nll``, where ``nll`` is the behaviour-cloning term of CPO (eq. 4):
    ``chosen_nll`` if given, else the token-level mean NLL of the chosen responses,
    ``-sum_i lc_i / sum_i n_c,i`` (needs ``chosen_lengths``). Pure SimPO is ``kind="simpo", nll_coef=0``
    (:func:`simpo_loss`); ``nll_coef > 0`` with ``simpo`` is TRL's "CPO-SimPO".

    This is TRL 1.20's ``CPOTrainer.cpo_loss`` + ``get_batch_loss_metrics`` (``cpo_alpha`` = ``nll_coef``,
    ``simpo_gamma`` = ``gamma``; its ``alpha`` AlphaPO transform is not offered).

    Naive form (python floats), per pair::

        d = (pc / nc - pr / nr) if kind in ("ipo", "simpo") else (pc - pr)
        sigmoid: (1 - eps) * log(1 + exp(-beta * d)) + eps * log(1 + exp(beta * d))
        simpo:   same with beta * d - gamma in place of beta * d
        hinge:   max(0, 1 - beta * d);   ipo: (d - 1 / (2 * beta)) ** 2
        loss = mean(losses) + nll_coef * (-sum(pc) / sum(nc))

    Stats (TRL's names): ``loss``, ``nll_loss``, ``rewards/chosen`` = mean ``beta * lc``,
    ``rewards/rejected``, ``rewards/margins``, ``rewards/accuracies``, ``logps/chosen`` and
    ``logps/rejected`` (means of ``lc``, ``lr`` as the loss sees them: averaged for ipo/simpo).
    """
    _check_pair(policy_chosen_logps, policy_rejected_logps, "policy_chosen_logps", "policy_rejected_logps")
    if kind not in CPO_KINDS:
        raise ValueError(f"kind must be one of {'|'.join(CPO_KINDS)}, got {kind!r}")
    if not beta > 0:
        raise ValueError(f"beta must be > 0, got {beta}")
    if not 0.0 <= label_smoothing < 0.5:
        raise ValueError(f"label_smoothing must be in [0, 0.5), got {label_smoothing}")
    if label_smoothing and kind not in ("sigmoid", "simpo"):
        raise ValueError(f"label_smoothing applies to kind='sigmoid' or 'simpo' only, not {kind!r}")
    if nll_coef < 0:
        raise ValueError(f"nll_coef must be >= 0, got {nll_coef}")

    lc, lr = policy_chosen_logps, policy_rejected_logps
    if kind in ("ipo", "simpo"):
        n_c, n_r = _lengths(lc, chosen_lengths, rejected_lengths)
        lc, lr = lc / n_c, lr / n_r
    loss = _margin_losses(lc - lr, kind, beta, label_smoothing, gamma if kind == "simpo" else 0.0).mean()
    if nll_coef:
        if chosen_nll is None:
            if chosen_lengths is None:
                raise ValueError("nll_coef > 0 needs chosen_nll or chosen_lengths")
            chosen_nll = _response_nll(policy_chosen_logps, chosen_lengths)
        loss = loss + nll_coef * chosen_nll
    stats = _pair_stats(loss, beta * lc, beta * lr, lc, lr)
    stats["nll_loss"] = _f(chosen_nll) if chosen_nll is not None else 0.0
    return loss, stats


def simpo_loss(
    policy_chosen_logps: torch.Tensor,
    policy_rejected_logps: torch.Tensor,
    chosen_lengths: torch.Tensor,
    rejected_lengths: torch.Tensor,
    beta: float = 2.0,
    gamma: float = 0.5,
    label_smoothing: float = 0.0,
) -> tuple[torch.Tensor, dict[str, float]]:
    """SimPO (Meng et al. 2024, eq. 6): ``-log sigmoid(beta (lc / n_c - lr / n_r) - gamma)``, no reference.

    The reward is the length-normalised log-likelihood ``beta / |y| * log pi(y|x)`` (the quantity that
    generation ranks by), and ``gamma`` is a target reward margin. :func:`cpo_loss` with
    ``kind="simpo", nll_coef=0`` (TRL: ``CPOTrainer`` with ``loss_type="simpo"``, ``cpo_alpha=0``).
    """
    return cpo_loss(policy_chosen_logps, policy_rejected_logps, beta, "simpo", label_smoothing,
                    chosen_lengths=chosen_lengths, rejected_lengths=rejected_lengths, gamma=gamma, nll_coef=0.0)


def _log1mexp(x: torch.Tensor) -> torch.Tensor:
    """``log(1 - exp(x))`` for ``x < 0``, stable on both sides of ``-ln 2`` (Maechler 2012)."""
    return torch.where(x < -math.log(2.0), torch.log1p(-torch.exp(x)), torch.log(-torch.expm1(x)))


def orpo_loss(
    policy_chosen_logps: torch.Tensor,
    policy_rejected_logps: torch.Tensor,
    chosen_lengths: torch.Tensor,
    rejected_lengths: torch.Tensor,
    lam: float = 0.1,
    chosen_nll: torch.Tensor | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """ORPO (Hong et al. 2024, eqs. 4-7): SFT's NLL plus ``lam`` times an odds-ratio term; no reference.

    With the per-token average log-likelihoods ``a = log pi(y|x) / |y|`` (eq. 4's ``P`` is their exp),
    ``odds(y) = P / (1 - P)`` and ``log odds = a - log(1 - exp(a))``; the odds-ratio term is
    ``L_OR = -log sigmoid(log odds(y_c) - log odds(y_r))`` (eq. 7) and

        ``loss = nll + lam * mean(L_OR)``   (eq. 6).

    ``nll`` is ``chosen_nll`` if given, else the token-level mean NLL of the chosen responses
    ``-sum_i lc_i / sum_i n_c,i`` (the paper's L_SFT). TRL 1.20's ``ORPOTrainer`` computes its NLL over
    prompt AND response tokens; pass that as ``chosen_nll`` to reproduce it exactly. ``lam`` is TRL's
    ``beta``. Inputs as :func:`cpo_loss`: summed log-probs and token counts ``[B]``.

    Naive form (python floats), per pair::

        ac, ar = pc / nc, pr / nr
        log_odds = (ac - ar) - (log(1 - exp(ac)) - log(1 - exp(ar)))
        l_or = log(1 + exp(-log_odds))
        loss = -sum(pc) / sum(nc) + lam * mean(l_or)

    Stats (TRL's names): ``loss``, ``nll_loss``, ``log_odds_ratio`` (mean ``log sigmoid(log_odds)``),
    ``log_odds_chosen`` (mean ``log_odds``), ``rewards/chosen`` = mean ``lam * ac``, ``rewards/rejected``,
    ``rewards/margins``, ``rewards/accuracies``, ``logps/chosen``, ``logps/rejected`` (means of ac, ar).
    """
    _check_pair(policy_chosen_logps, policy_rejected_logps, "policy_chosen_logps", "policy_rejected_logps")
    if not lam >= 0:
        raise ValueError(f"lam must be >= 0, got {lam}")
    n_c, n_r = _lengths(policy_chosen_logps, chosen_lengths, rejected_lengths)
    ac, ar = policy_chosen_logps / n_c, policy_rejected_logps / n_r
    log_odds = (ac - ar) - (_log1mexp(ac) - _log1mexp(ar))
    ratio = F.logsigmoid(log_odds)
    nll = _response_nll(policy_chosen_logps, chosen_lengths) if chosen_nll is None else chosen_nll
    loss = nll - lam * ratio.mean()
    stats = _pair_stats(loss, lam * ac, lam * ar, ac, ar)
    stats.update({"nll_loss": _f(nll), "log_odds_ratio": _f(ratio.mean()), "log_odds_chosen": _f(log_odds.mean())})
    return loss, stats


# ------------------------------------------------------------------------------------ unpaired (KTO)
__all__ += ["kto_loss", "KTO_KINDS"]

KTO_KINDS = ("kto", "apo_zero_unpaired")


def kto_loss(
    policy_logps: torch.Tensor,
    ref_logps: torch.Tensor,
    labels: torch.Tensor,
    beta: float = 0.1,
    *,
    policy_kl_logps: torch.Tensor | None = None,
    ref_kl_logps: torch.Tensor | None = None,
    desirable_weight: float = 1.0,
    undesirable_weight: float = 1.0,
    kind: str = "kto",
) -> tuple[torch.Tensor, dict[str, float]]:
    """KTO (Ethayarajh et al. 2024, eq. 7): learn from single responses labelled desirable or not.

    Inputs ``[B]``: ``policy_logps`` / ``ref_logps`` summed response log-probs of each (prompt,
    completion) example; ``labels`` ``[B]`` bool/0-1, True = desirable (thumbs-up). With the implied reward
    ``r = log pi(y|x) - log ref(y|x)`` and the reference point ``z0``, the per-example losses are

    * desirable:   ``w_d * (1 - sigmoid(beta * (r - z0)))``,
    * undesirable: ``w_u * (1 - sigmoid(beta * (z0 - r)))``,

    and the loss is their mean over ALL B examples (TRL's ``losses.nanmean()``). ``z0`` estimates
    KL(pi || ref) on the batch, as TRL does: the mean log-ratio on MISMATCHED pairs (each prompt with another
    example's completion; TRL rotates completions by one within the batch), ``z0 = max(0, mean(policy_kl_logps
    - ref_kl_logps))``, detached (the paper: no gradient through z0). Without ``policy_kl_logps`` z0 = 0 (TRL's
    ``calculate_KL=False``). ``kind="apo_zero_unpaired"`` (D'Oosterlinck et al. 2024) ignores z0 and uses
    ``1 - sigmoid(beta r)`` / ``sigmoid(beta r)``. Paper eq. 8: when desirable and undesirable counts differ,
    choose ``w_d n_d / (w_u n_u)`` in [1, 4/3].

    Naive form (python floats)::

        z0 = max(0, sum(pk - rk for pk, rk in zip(policy_kl, ref_kl)) / len(policy_kl))
        for p, r, y in zip(policy, ref, labels):
            h = p - r
            losses.append(wd * (1 - sig(beta * (h - z0))) if y else wu * (1 - sig(beta * (z0 - h))))
        loss = sum(losses) / len(losses)

    Stats (TRL's names): ``loss``, ``kl`` (z0), ``rewards/chosen`` = mean ``beta * r`` over desirable
    examples, ``rewards/rejected`` over undesirable, ``rewards/margins`` (their difference; 0 when either
    side is absent), ``logps/chosen``, ``logps/rejected`` (policy means), ``n_desirable``, ``n_undesirable``.
    A side with no example in the batch reports 0 for its means.
    """
    if policy_logps.shape != ref_logps.shape or policy_logps.dim() != 1:
        raise ValueError(f"policy_logps {tuple(policy_logps.shape)} and ref_logps {tuple(ref_logps.shape)} "
                         "must both be [B]")
    if labels.shape != policy_logps.shape:
        raise ValueError(f"labels {tuple(labels.shape)} must be [B] like policy_logps {tuple(policy_logps.shape)}")
    if kind not in KTO_KINDS:
        raise ValueError(f"kind must be one of {'|'.join(KTO_KINDS)}, got {kind!r}")
    if not beta > 0:
        raise ValueError(f"beta must be > 0, got {beta}")
    if desirable_weight < 0 or undesirable_weight < 0:
        raise ValueError("desirable_weight and undesirable_weight must be >= 0")
    if (policy_kl_logps is None) != (ref_kl_logps is None):
        raise ValueError("pass both policy_kl_logps and ref_kl_logps, or neither")

    good = labels.to(torch.bool)
    if policy_kl_logps is None:
        z0 = torch.zeros((), dtype=policy_logps.dtype, device=policy_logps.device)
    else:
        _check_pair(policy_kl_logps, ref_kl_logps, "policy_kl_logps", "ref_kl_logps")
        z0 = (policy_kl_logps.detach() - ref_kl_logps.detach()).mean().clamp(min=0)
    logratios = policy_logps - ref_logps.detach()
    if kind == "kto":
        desirable = 1.0 - torch.sigmoid(beta * (logratios - z0))
        undesirable = 1.0 - torch.sigmoid(beta * (z0 - logratios))
    else:  # apo_zero_unpaired
        desirable = 1.0 - torch.sigmoid(beta * logratios)
        undesirable = torch.sigmoid(beta * logratios)
    losses = torch.where(good, desirable_weight * desirable, undesirable_weight * undesirable)
    loss = losses.mean()

    with torch.no_grad():
        rewards = beta * logratios.detach()
        n_good, n_bad = int(good.sum()), int((~good).sum())

        def side_mean(x: torch.Tensor, sel: torch.Tensor, n: int) -> float:
            return _f(x[sel].sum() / n) if n else 0.0

        chosen = side_mean(rewards, good, n_good)
        rejected = side_mean(rewards, ~good, n_bad)
        stats = {
            "loss": _f(loss),
            "kl": _f(z0),
            "rewards/chosen": chosen,
            "rewards/rejected": rejected,
            "rewards/margins": chosen - rejected if n_good and n_bad else 0.0,
            "logps/chosen": side_mean(policy_logps.detach(), good, n_good),
            "logps/rejected": side_mean(policy_logps.detach(), ~good, n_bad),
            "n_desirable": float(n_good),
            "n_undesirable": float(n_bad),
        }
    return loss, stats
