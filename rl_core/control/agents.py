"""MLP actor-critics for Gymnasium control: a categorical policy (Discrete) or a diagonal Gaussian
with a state-independent log-std (Box), and an optional separate value MLP.

The log-probabilities and entropies are written out by hand rather than through
``torch.distributions``: for a 64-unit MLP the distribution objects' argument checks cost more than
the network. The formulas (per action dimension, summed for the Gaussian)::

    categorical: log pi(a|s) = log_softmax(logits)[a],   H = -sum_a p_a log p_a
    gaussian:    log pi(a|s) = -(a - mu)^2 / (2 sigma^2) - log sigma - log(2 pi) / 2,
                 H = 1/2 + log(2 pi) / 2 + log sigma

Shapes: ``obs`` ``[N, obs_dim]``; ``actions`` ``[N]`` (int64, Discrete) or ``[N, act_dim]`` (Box);
``logprobs``, ``entropy``, ``values`` ``[N]``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from rl_core.infra.config import UserError
from rl_core.kl import categorical_kl, diag_gaussian_kl

_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


def action_spec(space: Any) -> dict[str, Any]:
    """Describe a single-env action space as ``{"kind": "discrete", "n"}`` or ``{"kind": "box", "dim",
    "low", "high"}``; any other space is a UserError."""
    from gymnasium import spaces

    if isinstance(space, spaces.Discrete):
        if int(space.start) != 0:
            raise UserError(f"unsupported action space {space}: Discrete spaces must start at 0")
        return {"kind": "discrete", "n": int(space.n)}
    if isinstance(space, spaces.Box) and len(space.shape) == 1:
        return {"kind": "box", "dim": int(space.shape[0]), "low": np.asarray(space.low, dtype=np.float32),
                "high": np.asarray(space.high, dtype=np.float32)}
    raise UserError(f"unsupported action space {space}: rlhf control supports Discrete and 1-D Box actions")


def observation_dim(space: Any) -> int:
    from gymnasium import spaces

    if isinstance(space, spaces.Box) and len(space.shape) == 1:
        return int(space.shape[0])
    raise UserError(f"unsupported observation space {space}: rlhf control supports 1-D Box observations")


# the activations :func:`mlp` builds, as (torch, numpy) functions: run_mlp and ActorCritic.rollout_sampler
_ACTIVATIONS: dict[type, tuple[Callable[[torch.Tensor], torch.Tensor], Callable[[np.ndarray], np.ndarray]]] = {
    nn.Tanh: (torch.tanh, np.tanh),
    nn.ReLU: (torch.relu, lambda x: np.maximum(x, 0.0)),
}


def run_mlp(net: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    """``net(x)`` for an :func:`mlp` without ``nn.Module.__call__`` per layer: the same ``F.linear`` and
    activation ops in the same order (so bit-identical results), minus the hook dispatch, which is a
    measurable share of a 64-unit policy's forward on the one-row-per-env batch of every env step."""
    for layer in net:
        if type(layer) is nn.Linear:
            x = F.linear(x, layer.weight, layer.bias)
        elif type(layer) in _ACTIVATIONS:
            x = _ACTIVATIONS[type(layer)][0](x)
        else:
            x = layer(x)
    return x


def mlp(sizes: list[int], activation: str, ortho_init: bool, out_gain: float) -> nn.Sequential:
    """Linear layers with ``activation`` between them; orthogonal init as in SB3/CleanRL (hidden gain
    sqrt 2, output gain ``out_gain``, zero biases)."""
    act = {"tanh": nn.Tanh, "relu": nn.ReLU}[activation]
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        linear = nn.Linear(sizes[i], sizes[i + 1])
        if ortho_init:
            last = i == len(sizes) - 2
            nn.init.orthogonal_(linear.weight, gain=out_gain if last else math.sqrt(2.0))
            nn.init.zeros_(linear.bias)
        layers.append(linear)
        if i < len(sizes) - 2:
            layers.append(act())
    return nn.Sequential(*layers)


class ActorCritic(nn.Module):
    """Separate actor and critic MLPs (no shared trunk: the usual choice for classic control).

    ``critic=False`` builds a policy-only agent (plain REINFORCE): ``values`` are then ``None``.
    """

    def __init__(self, obs_dim: int, spec: dict[str, Any], hidden_sizes: list[int], activation: str = "tanh",
                 ortho_init: bool = True, log_std_init: float = 0.0, critic: bool = True):
        super().__init__()
        self.kind = spec["kind"]
        out = spec["n"] if self.kind == "discrete" else spec["dim"]
        self.actor = mlp([obs_dim, *hidden_sizes, out], activation, ortho_init, out_gain=0.01)
        self.critic = mlp([obs_dim, *hidden_sizes, 1], activation, ortho_init, out_gain=1.0) if critic else None
        if self.kind == "box":
            self.log_std = nn.Parameter(torch.full((out,), float(log_std_init)))

    def value(self, obs: torch.Tensor) -> torch.Tensor | None:
        return None if self.critic is None else run_mlp(self.critic, obs).squeeze(-1)

    def act(self, obs: torch.Tensor, generator: torch.Generator | None = None, deterministic: bool = False
            ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """Sample (or, deterministic, take the argmax / mean) actions: ``(actions, logprobs, values)``.

        Box actions are returned UNCLIPPED; the rollout clips a copy to the env bounds for stepping. (The
        rollout itself samples through :meth:`rollout_sampler`, the same policy in numpy.)
        """
        out = run_mlp(self.actor, obs)
        if self.kind == "discrete":
            logp_all = torch.log_softmax(out, dim=-1)
            if deterministic:
                actions = out.argmax(dim=-1)
            else:
                # inverse-CDF sampling: a = #{k : cdf_k <= u}, u ~ U[0, 1) (cheaper than multinomial
                # for a few actions; the clamp guards cdf_{n-1} rounding below 1)
                u = torch.rand(out.shape[:-1] + (1,), generator=generator)
                cdf = logp_all.exp().cumsum(dim=-1)
                actions = (cdf <= u).sum(dim=-1).clamp_(max=out.shape[-1] - 1)
            logprobs = logp_all.gather(-1, actions.unsqueeze(-1)).squeeze(-1)
        else:
            std = self.log_std.exp()
            actions = out if deterministic else out + std * torch.randn(out.shape, generator=generator)
            logprobs = self._gaussian_logprob(out, actions)
        return actions, logprobs, self.value(obs)

    def rollout_sampler(self, generator: torch.Generator | None, n_steps: int, n_envs: int
                        ) -> Callable[[int, np.ndarray], np.ndarray]:
        """The rollout's per-step sampler, ``(t, obs [N, obs_dim] float32) -> actions`` (numpy), for a
        rollout of ``n_steps`` steps of ``n_envs`` envs under the current (fixed) weights.

        The same policy as :meth:`act`, written in numpy on a copy of the actor's weights: on the
        few-rows-per-step batch of a rollout a 64-unit MLP costs about 1 us per numpy op against about 4
        per torch op, and the step is all dispatch. Discrete: the inverse-CDF draw of :meth:`act` with its
        uniforms drawn up front as one ``[n_steps, n_envs, 1]`` tensor (the generator's stream is the same
        as ``n_steps`` draws of ``[n_envs, 1]``). Box: ``mean + std * eps`` with ``eps`` drawn from the
        generator each step (a batched normal draw takes another stream). The two libraries' BLAS round
        the last bit differently, so a probability can differ by an ulp from the torch forward; the
        rollout's log-probs are computed afterwards in one batch by :meth:`evaluate` (torch), which the
        update then differentiates against.
        """
        layers = []
        for layer in self.actor:
            if type(layer) is nn.Linear:
                layers.append((np.ascontiguousarray(layer.weight.detach().numpy().T), layer.bias.detach().numpy().copy()))
            elif type(layer) in _ACTIVATIONS:
                layers.append(_ACTIVATIONS[type(layer)][1])
            else:
                raise TypeError(f"rollout_sampler: unsupported actor layer {type(layer).__name__}")

        def forward(x: np.ndarray) -> np.ndarray:
            for layer in layers:
                x = x @ layer[0] + layer[1] if type(layer) is tuple else layer(x)
            return x

        if self.kind == "discrete":
            u = torch.rand((n_steps, n_envs, 1), generator=generator).numpy()
            last = self.actor[-1].out_features - 1

            def sample(t: int, obs: np.ndarray) -> np.ndarray:
                logits = forward(obs)
                cdf = np.cumsum(np.exp(logits - logits.max(axis=-1, keepdims=True)), axis=-1)
                # a = #{k : cdf_k <= u * total}; the minimum guards rounding of the last cdf entry
                return np.minimum((cdf <= u[t] * cdf[:, -1:]).sum(axis=-1), last)
        else:
            std = self.log_std.detach().exp().numpy().copy()

            def sample(t: int, obs: np.ndarray) -> np.ndarray:
                mean = forward(obs)
                return mean + std * torch.randn(mean.shape, generator=generator).numpy()
        return sample

    def evaluate(self, obs: torch.Tensor, actions: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """``(logprobs, entropy, values)`` of given actions under the current parameters."""
        out = self.actor(obs)
        if self.kind == "discrete":
            logp_all = torch.log_softmax(out, dim=-1)
            logprobs = logp_all.gather(-1, actions.long().unsqueeze(-1)).squeeze(-1)
            entropy = -(logp_all.exp() * logp_all).sum(dim=-1)
        else:
            logprobs = self._gaussian_logprob(out, actions)
            entropy = (0.5 + _HALF_LOG_2PI + self.log_std).sum().expand(out.shape[0])
        return logprobs, entropy, self.value(obs)

    def distribution(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The policy's distribution parameters at ``obs``, detached: ``(logits, None)`` (Discrete) or
        ``(mean, log_std)`` (Box); :meth:`logprobs_and_kl` measures the KL from them."""
        with torch.no_grad():
            return self.actor(obs), (self.log_std.detach().clone() if self.kind == "box" else None)

    def logprobs_and_kl(self, obs: torch.Tensor, actions: torch.Tensor,
                        old: tuple[torch.Tensor, torch.Tensor | None]) -> tuple[torch.Tensor, torch.Tensor]:
        """``(logprobs, kl)``, both ``[N]``: log-probs of ``actions`` and the exact KL(old(.|s) || pi(.|s))
        per state, ``old`` from :meth:`distribution` (one actor forward for both; TRPO's trust region)."""
        out = self.actor(obs)
        if self.kind == "discrete":
            logprobs = torch.log_softmax(out, dim=-1).gather(-1, actions.long().unsqueeze(-1)).squeeze(-1)
            return logprobs, categorical_kl(old[0], out)
        return self._gaussian_logprob(out, actions), diag_gaussian_kl(old[0], old[1], out, self.log_std)

    def _gaussian_logprob(self, mean: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        z = (actions - mean) * torch.exp(-self.log_std)
        return (-0.5 * z * z - self.log_std - _HALF_LOG_2PI).sum(dim=-1)


# ------------------------------------------------------------------------- off-policy agents
class EnsembleMLP(nn.Module):
    """K independent MLPs evaluated as one batched matmul per layer (``torch.baddbmm``): TD3's and SAC's
    twin critics cost one kernel per layer instead of two. Init as ``nn.Linear``'s default (uniform
    in +-1/sqrt(fan_in), weights and biases), what SB3 uses for these critics.

    ``forward(x)``: ``x`` ``[B, in]`` (shared by all members) -> ``[K, B, out]``.
    """

    def __init__(self, k: int, sizes: list[int], activation: str):
        super().__init__()
        self.act = {"tanh": torch.tanh, "relu": torch.relu}[activation]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
            bound = 1.0 / math.sqrt(fan_in)
            self.weights.append(nn.Parameter(torch.empty(k, fan_in, fan_out).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(torch.empty(k, 1, fan_out).uniform_(-bound, bound)))
        self.k = k

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = x.unsqueeze(0).expand(self.k, *x.shape)
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            h = torch.baddbmm(b, h, w)
            if i < last:
                h = self.act(h)
        return h


class QNetwork(nn.Module):
    """DQN's action-value network ``Q(s, .)``: ``[N, obs_dim] -> [N, n_actions]`` (Mnih et al. 2015).

    ``act`` is the greedy policy (the evaluator's deterministic policy); exploration is the trainer's.
    """

    def __init__(self, obs_dim: int, n_actions: int, hidden_sizes: list[int], activation: str = "relu"):
        super().__init__()
        self.net = mlp([obs_dim, *hidden_sizes, n_actions], activation, ortho_init=False, out_gain=1.0)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return run_mlp(self.net, obs)

    def act(self, obs: torch.Tensor, generator: torch.Generator | None = None, deterministic: bool = True
            ) -> tuple[torch.Tensor, None, None]:
        return run_mlp(self.net, obs).argmax(dim=-1), None, None


class ContinuousActor(nn.Module):
    """Actor for Box actions in ``[low, high]``, acting in the normalised box ``[-1, 1]^D``.

    * ``kind="deterministic"``: ``a = tanh(mu(s))`` (DDPG, Lillicrap et al. 2016; TD3, Fujimoto et al. 2018).
    * ``kind="squashed_gaussian"``: ``u ~ N(mu(s), sigma(s)^2)``, ``a = tanh(u)`` (SAC, Haarnoja et al. 2018,
      Appendix C), with the change-of-variables log-density
      ``log pi(a|s) = sum_d [log N(u_d; mu_d, sigma_d) - log(1 - tanh(u_d)^2)]``, the last term written
      stably as ``2 (log 2 - u - softplus(-2u))``; log sigma is clamped to [-20, 2] as in SB3.

    ``sample(obs, generator)`` returns ``(actions, logprobs)`` (reparameterised: differentiable in the
    actor's parameters); ``act`` returns ENV-scale actions for the evaluator and the rollout.
    """

    LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0

    def __init__(self, obs_dim: int, spec: dict[str, Any], hidden_sizes: list[int], activation: str = "relu",
                 kind: str = "deterministic"):
        super().__init__()
        self.kind = kind
        dim = spec["dim"]
        out = dim if kind == "deterministic" else 2 * dim
        self.net = mlp([obs_dim, *hidden_sizes, out], activation, ortho_init=False, out_gain=1.0)
        low, high = torch.as_tensor(spec["low"]), torch.as_tensor(spec["high"])
        self.register_buffer("scale", (high - low) / 2.0)
        self.register_buffer("offset", (high + low) / 2.0)

    def _mean_log_std(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = run_mlp(self.net, obs).chunk(2, dim=-1)
        return mean, log_std.clamp(self.LOG_STD_MIN, self.LOG_STD_MAX)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """The deterministic action in [-1, 1]^D (the mean's tanh for the squashed Gaussian)."""
        if self.kind == "deterministic":
            return torch.tanh(run_mlp(self.net, obs))
        return torch.tanh(self._mean_log_std(obs)[0])

    def sample(self, obs: torch.Tensor, generator: torch.Generator | None = None
               ) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = self._mean_log_std(obs)
        eps = torch.randn(mean.shape, generator=generator)
        u = mean + log_std.exp() * eps
        logprobs = (-0.5 * eps * eps - log_std - _HALF_LOG_2PI
                    - 2.0 * (math.log(2.0) - u - torch.nn.functional.softplus(-2.0 * u))).sum(dim=-1)
        return torch.tanh(u), logprobs

    def to_env(self, actions: torch.Tensor) -> torch.Tensor:
        """[-1, 1]^D -> [low, high]."""
        return actions * self.scale + self.offset

    def act(self, obs: torch.Tensor, generator: torch.Generator | None = None, deterministic: bool = True
            ) -> tuple[torch.Tensor, None, None]:
        return self.to_env(self(obs)), None, None
