"""Preference losses: learning from pairs (chosen preferred to rejected).

Every function is pure and returns ``(loss, stats)``: ``loss`` a 0-d tensor to minimise, ``stats`` a dict
of detached python floats with fixed names. Shapes: per-pair tensors are ``[B]`` (one entry per pair).

* :func:`bradley_terry_loss` -- reward modelling: fit a scalar reward r so that
  ``P(chosen > rejected) = sigmoid(r_chosen - r_rejected)`` (Bradley-Terry; seed notes sec. 6.1.1).
* DPO-family losses on policy / reference log-probs live here too (``beta`` is DPO's inverse
  temperature and is used by DPO only).

Stats names follow TRL's RewardTrainer: ``accuracy``, ``margin``, ``mean_reward``, ``min_reward``,
``max_reward``; plus ``loss``, ``bt_loss`` (the Bradley-Terry term alone), ``center_loss`` (the centring
term before its coefficient), ``chosen_reward`` and ``rejected_reward`` (means).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["bradley_terry_loss", "preference_accuracy"]


def _f(x: torch.Tensor) -> float:
    return float(x.detach())


def _check_pair(a: torch.Tensor, b: torch.Tensor, a_name: str, b_name: str) -> None:
    if a.shape != b.shape or a.dim() != 1:
        raise ValueError(f"{a_name} {tuple(a.shape)} and {b_name} {tuple(b.shape)} must both be [B]")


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
__all__ += ["dpo_loss", "DPO_KINDS"]

DPO_KINDS = ("sigmoid", "ipo", "cdpo", "hinge")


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
) -> tuple[torch.Tensor, dict[str, float]]:
    """The DPO family of losses on sequence log-probs (Rafailov et al. 2023; seed notes sec. 6.1.2).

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

    chosen_logratios = policy_chosen_logps - ref_chosen_logps.detach()
    rejected_logratios = policy_rejected_logps - ref_rejected_logps.detach()
    h = chosen_logratios - rejected_logratios
    if kind == "sigmoid":
        losses = -F.logsigmoid(beta * h)
    elif kind == "cdpo":
        losses = -(1.0 - label_smoothing) * F.logsigmoid(beta * h) - label_smoothing * F.logsigmoid(-beta * h)
    elif kind == "hinge":
        losses = torch.relu(1.0 - beta * h)
    else:  # ipo
        if (chosen_lengths is None) != (rejected_lengths is None):
            raise ValueError("pass both chosen_lengths and rejected_lengths, or neither")
        if chosen_lengths is not None:
            n_c = chosen_lengths.detach().to(h.dtype).clamp(min=1.0)
            n_r = rejected_lengths.detach().to(h.dtype).clamp(min=1.0)
            _check_pair(h, n_c, "logps", "chosen_lengths")
            _check_pair(h, n_r, "logps", "rejected_lengths")
            h = chosen_logratios / n_c - rejected_logratios / n_r
        losses = (h - 1.0 / (2.0 * beta)) ** 2
    loss = losses.mean()

    with torch.no_grad():
        chosen_rewards = beta * chosen_logratios.detach()
        rejected_rewards = beta * rejected_logratios.detach()
        stats = {
            "loss": _f(loss),
            "rewards/chosen": _f(chosen_rewards.mean()),
            "rewards/rejected": _f(rejected_rewards.mean()),
            "rewards/margins": _f((chosen_rewards - rejected_rewards).mean()),
            "rewards/accuracies": _f((chosen_rewards > rejected_rewards).to(chosen_rewards.dtype).mean()),
            "logps/chosen": _f(policy_chosen_logps.detach().mean()),
            "logps/rejected": _f(policy_rejected_logps.detach().mean()),
        }
    return loss, stats
