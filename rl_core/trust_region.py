"""Natural policy gradient and TRPO: conjugate gradient on Fisher-vector products, the KL-scaled
natural step and the backtracking line search on the surrogate.

The natural gradient (Kakade 2001) preconditions the policy gradient ``g`` with the inverse Fisher
matrix ``F = E[grad log pi grad log pi^T]``; TRPO (Schulman et al. 2015, sec. 6 and Appendix C)
solves ``F s = g`` by conjugate gradient (F is never formed, only products ``F v``), scales the
step to the KL radius ``delta`` -- ``beta = sqrt(2 delta / s^T F s)``, from the quadratic model
``KL ~ 1/2 beta^2 s^T F s`` -- and backtracks until the sampled KL is within ``delta`` and the
surrogate ``L(theta) = mean(exp(logprobs - old_logprobs) * advantages)`` improves.

The KL is the mean over the rollout's states of the exact KL(pi_old(.|s_i) || pi_theta(.|s_i)) between
the action DISTRIBUTIONS (Schulman et al. 2015, sec. 5, "single path"; :func:`rl_core.kl.categorical_kl`,
:func:`rl_core.kl.diag_gaussian_kl`), whenever the policy can give it. Its gradient at theta_old is 0 and
its Hessian there is the Fisher matrix ``mean_i E_{a ~ pi(.|s_i)}[grad log pi(a|s_i) grad log pi(a|s_i)^T]``,
the expectation over actions taken exactly. So the Fisher-vector product is the Hessian-vector product of
that KL (Pearlmutter 1994: two backward passes). A policy that gives only log-probs of the sampled actions
falls back to the k3 estimate (:func:`rl_core.kl.kl_estimate`) ``mean(exp(d) - 1 - d)``,
``d = logprobs - old_logprobs``, whose Hessian at theta_old is the EMPIRICAL Fisher
``mean_i grad log pi(a_i|s_i) grad log pi(a_i|s_i)^T``: one sampled action per state, so a noisier matrix.

Parameters travel as one flat vector (``torch.nn.utils.parameters_to_vector``). The functions here
are pure except :func:`trust_region_update`, which writes the accepted parameters (as an optimiser
step would).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Literal

import torch
from torch.nn.utils import parameters_to_vector, vector_to_parameters

from rl_core.kl import kl_estimate

__all__ = [
    "conjugate_gradient",
    "fisher_vector_product",
    "natural_step",
    "backtracking_line_search",
    "policy_kl",
    "surrogate_objective",
    "trust_region_update",
]


def conjugate_gradient(matvec: Callable[[torch.Tensor], torch.Tensor], b: torch.Tensor, iters: int = 10,
                       tol: float = 1e-10) -> torch.Tensor:
    """Approximately solve ``A x = b`` for symmetric positive definite A given only ``matvec(v) = A v``
    (Hestenes & Stiefel 1952; Nocedal & Wright 2006, Algorithm 5.2), starting from x = 0 and stopping
    after ``iters`` iterations or when the squared residual ``r^T r`` falls below ``tol``.

    In exact arithmetic it solves an n-dimensional system in n iterations.
    """
    x = torch.zeros_like(b)
    r = b.clone()
    p = b.clone()
    rr = torch.dot(r, r)
    for _ in range(iters):
        if float(rr) < tol:
            break
        ap = matvec(p)
        alpha = rr / torch.dot(p, ap)
        x = x + alpha * p
        r = r - alpha * ap
        rr_new = torch.dot(r, r)
        p = r + (rr_new / rr) * p
        rr = rr_new
    return x


def fisher_vector_product(kl: torch.Tensor, params: Sequence[torch.Tensor], damping: float = 0.0
                          ) -> Callable[[torch.Tensor], torch.Tensor]:
    """``v -> (H_kl + damping I) v``, the Hessian of the scalar ``kl`` w.r.t. ``params`` (flattened)
    applied to a flat vector v; at theta = theta_old that Hessian is the Fisher matrix (see module
    docstring). The first backward pass is done once here (``create_graph=True``); each product is
    one more backward pass. ``damping`` (Tikhonov) keeps CG stable when F is near singular.
    """
    grads = torch.autograd.grad(kl, list(params), create_graph=True)
    flat_grad = torch.cat([g.reshape(-1) for g in grads])

    def fvp(v: torch.Tensor) -> torch.Tensor:
        hv = torch.autograd.grad(torch.dot(flat_grad, v.detach()), list(params), retain_graph=True)
        return torch.cat([h.reshape(-1) for h in hv]) + damping * v

    return fvp


def natural_step(direction: torch.Tensor, fvp_direction: torch.Tensor, max_kl: float) -> torch.Tensor:
    """Scale the natural direction ``s = F^-1 g`` to the KL radius: ``s * sqrt(2 max_kl / s^T F s)``
    (Schulman et al. 2015, Appendix C). ``fvp_direction`` is ``F s``."""
    shs = torch.dot(direction, fvp_direction).clamp_min(1e-12)
    return direction * torch.sqrt(2.0 * max_kl / shs)


def backtracking_line_search(evaluate: Callable[[torch.Tensor], tuple[float, float]], x0: torch.Tensor,
                             full_step: torch.Tensor, objective0: float, max_kl: float,
                             shrink: float = 0.8, max_backtracks: int = 10
                             ) -> tuple[torch.Tensor, dict[str, float]]:
    """Try ``x0 + shrink^k * full_step`` for k = 0, 1, ...; accept the first whose surrogate improves
    on ``objective0`` and whose KL is at most ``max_kl`` (Schulman et al. 2015, sec. 6). If none does,
    return ``x0`` (no update).

    ``evaluate(x) -> (objective, kl)`` at flat parameters x. Stats: ``step_fraction`` (shrink^k, 0
    when rejected), ``backtracks`` (k tried), ``accepted`` (1/0), ``approx_kl`` and ``improvement``
    at the accepted point (0 when rejected).
    """
    fraction = 1.0
    for k in range(max_backtracks):
        x = x0 + fraction * full_step
        objective, kl = evaluate(x)
        if math.isfinite(objective) and math.isfinite(kl) and kl <= max_kl and objective > objective0:
            return x, {"step_fraction": fraction, "backtracks": float(k), "accepted": 1.0,
                       "approx_kl": kl, "improvement": objective - objective0}
        fraction *= shrink
    return x0.clone(), {"step_fraction": 0.0, "backtracks": float(max_backtracks), "accepted": 0.0,
                        "approx_kl": 0.0, "improvement": 0.0}


def policy_kl(logprobs: torch.Tensor, old_logprobs: torch.Tensor) -> torch.Tensor:
    """Mean k3 estimate of KL(pi_old || pi_theta) on actions sampled from pi_old: the fallback when the policy
    gives no exact distribution KL (see module docstring)."""
    return kl_estimate(old_logprobs.detach(), logprobs, "k3").mean()


def surrogate_objective(logprobs: torch.Tensor, old_logprobs: torch.Tensor, advantages: torch.Tensor
                        ) -> torch.Tensor:
    """TRPO's importance-sampled surrogate ``mean(exp(logprobs - old_logprobs) * advantages)``
    (Schulman et al. 2015, eq. 14); its gradient at theta_old is the policy gradient."""
    return (torch.exp(logprobs - old_logprobs.detach()) * advantages.detach()).mean()


def trust_region_update(policy_fn: Callable[[], tuple[torch.Tensor, torch.Tensor | None]],
                        old_logprobs: torch.Tensor, advantages: torch.Tensor, params: Sequence[torch.nn.Parameter], *,
                        max_kl: float, kind: Literal["trpo", "npg"] = "trpo", cg_iters: int = 10,
                        cg_damping: float = 0.1, line_search_shrink: float = 0.8, line_search_max_iter: int = 10
                        ) -> dict[str, float]:
    """One TRPO (``kind="trpo"``) or natural-gradient (``kind="npg"``: the KL-scaled natural step,
    Kakade 2001, taken without line search) update of ``params``, written in place.

    Args:
        policy_fn: ``() -> (logprobs, kl)`` under the current params, both ``[N]``: the log-probs of the
            rollout's actions and the exact per-state KL(pi_old(.|s_i) || pi_theta(.|s_i)) of the action
            distributions (the old ones detached), or ``kl=None`` to use the k3 estimate on the actions
            (see module docstring). One call serves the surrogate, the Fisher and each line-search point.
        old_logprobs, advantages: ``[N]`` from the rollout (advantages already normalised if wanted).
        params: the policy's parameters (not the critic's).
        max_kl: the trust-region radius delta on the mean KL(pi_old || pi).

    Returns stats: ``policy_loss`` (minus the surrogate before the step), ``approx_kl`` (after),
    ``grad_norm`` (policy gradient), ``step_fraction``, ``backtracks``, ``accepted``, ``improvement``.
    """
    params = list(params)

    def kl_of(logprobs: torch.Tensor, kl: torch.Tensor | None) -> torch.Tensor:
        return policy_kl(logprobs, old_logprobs) if kl is None else kl.mean()

    logprobs, kl = policy_fn()
    surrogate = surrogate_objective(logprobs, old_logprobs, advantages)
    grads = torch.autograd.grad(surrogate, params, retain_graph=True)
    g = torch.cat([x.reshape(-1) for x in grads]).detach()
    fvp = fisher_vector_product(kl_of(logprobs, kl), params, cg_damping)
    direction = conjugate_gradient(fvp, g, iters=cg_iters)
    full_step = natural_step(direction, fvp(direction).detach(), max_kl).detach()
    x0 = parameters_to_vector(params).detach()
    objective0 = float(surrogate.detach())
    if not bool(torch.isfinite(full_step).all()):  # the caller's non-finite guard sees grad_norm
        return {"policy_loss": -objective0, "grad_norm": float("nan"), "step_fraction": 0.0, "backtracks": 0.0,
                "accepted": 0.0, "approx_kl": 0.0, "improvement": 0.0}

    def evaluate(x: torch.Tensor) -> tuple[float, float]:
        vector_to_parameters(x, params)
        with torch.no_grad():
            lp, kl_x = policy_fn()
            return float(surrogate_objective(lp, old_logprobs, advantages)), float(kl_of(lp, kl_x))

    if kind == "trpo":
        x, stats = backtracking_line_search(evaluate, x0, full_step, objective0, max_kl,
                                            line_search_shrink, line_search_max_iter)
        vector_to_parameters(x, params)
    elif kind == "npg":
        objective, kl_new = evaluate(x0 + full_step)
        stats = {"step_fraction": 1.0, "backtracks": 0.0, "accepted": 1.0, "approx_kl": kl_new,
                 "improvement": objective - objective0}
    else:
        raise ValueError(f"kind must be 'trpo' or 'npg', got {kind!r}")
    return {"policy_loss": -objective0, "grad_norm": float(g.norm()), **stats}
