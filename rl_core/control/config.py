"""ControlConfig: every knob of `rlhf control`, declared once (type, default, one-line help).

Stdlib only: the CLI imports this module to build ``--help`` without loading torch or gymnasium.
Defaults are a reasonable PPO on CartPole-v1; the experiments live in ``configs/control/*.yaml``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from rl_core.infra.config import check, check_positive, check_range, option

Algo = Literal["reinforce", "reinforce_baseline", "a2c", "ppo", "ppo_kl", "trpo", "npg", "dqn", "ddpg", "td3", "sac"]
OFF_POLICY = ("dqn", "ddpg", "td3", "sac")
TRUST_REGION = ("trpo", "npg")
DISCRETE_ONLY = ("dqn",)
CONTINUOUS_ONLY = ("ddpg", "td3", "sac")


@dataclass
class ControlConfig:
    # ---- run
    env_id: str = option("CartPole-v1", "Gymnasium environment id (Discrete or Box action space)")
    algo: Algo = option("ppo", "reinforce (reward-to-go) | reinforce_baseline (learned value baseline) | "
                               "a2c (actor-critic with GAE) | ppo (clipped) | ppo_kl (adaptive KL penalty) | "
                               "trpo | npg (natural gradient) | dqn (Discrete) | ddpg | td3 | sac (Box)")
    output_dir: str = option("runs/control", "run directory: config.yaml, metrics.jsonl, checkpoints, summary.json")
    seed: int = option(1, "seed of torch, the environments and the evaluation episodes (same seed, same run)")
    total_env_steps: int = option(100_000, "stop after this many environment transitions")
    torch_threads: int = option(1, "torch intra-op threads (1 is fastest for tiny MLPs; overrides --threads)")

    # ---- environments
    num_envs: int = option(8, "parallel environments in the training vector env")
    vectorization: Literal["sync", "vector_entry_point"] = option(
        "sync", "sync: SyncVectorEnv of gym.make envs; vector_entry_point: the env's native batched implementation "
                "(e.g. CartPole-v1), much faster when it exists")
    n_steps: int = option(128, "steps per environment in each rollout (batch = num_envs * n_steps)")
    norm_obs: bool = option(False, "normalise observations with a running mean/var (saved in the checkpoint)")
    norm_reward: bool = option(False, "scale rewards by the running std of the discounted return (VecNormalize-style)")
    clip_obs: float = option(10.0, "clip normalised observations to [-clip_obs, clip_obs]")
    clip_reward: float = option(10.0, "clip normalised rewards to [-clip_reward, clip_reward]")

    # ---- model
    hidden_sizes: list[int] = option([64, 64], "hidden layer widths of the actor and of the critic MLPs")
    activation: Literal["tanh", "relu"] = option("tanh", "hidden activation")
    ortho_init: bool = option(True, "orthogonal init (gain sqrt 2 hidden, 0.01 policy head, 1 value head)")
    log_std_init: float = option(0.0, "initial log-std of the Gaussian policy (Box action spaces)")

    # ---- optimisation
    lr: float = option(3e-4, "Adam learning rate")
    lr_schedule: Literal["constant", "linear"] = option("constant", "linear: anneal lr to 0 over total_env_steps")
    adam_eps: float = option(1e-5, "Adam epsilon")
    gamma: float = option(0.99, "discount")
    lam: float = option(0.95, "GAE lambda (a2c, ppo, ppo_kl)")
    n_epochs: int = option(10, "passes over each rollout (reinforce*/a2c: usually 1)")
    minibatch_size: int = option(256, "rows per gradient step; 0 = the whole rollout")
    clip_eps: float = option(0.2, "PPO ratio clip")
    clip_schedule: Literal["constant", "linear"] = option("constant", "linear: anneal clip_eps to 0 over training")
    value_clip_eps: float | None = option(None, "clip value predictions around the rollout's values (null: off)")
    vf_coef: float = option(0.5, "value-loss coefficient")
    ent_coef: float = option(0.0, "entropy-bonus coefficient")
    max_grad_norm: float | None = option(0.5, "global grad-norm clip (null: off)")
    on_nonfinite: Literal["skip", "stop"] = option("skip", "on a NaN/inf loss or gradient: skip that minibatch's "
                                                   "update, or stop with an error")
    normalize_advantages: bool = option(True, "whiten advantages per minibatch")
    target_kl: float | None = option(None, "ppo: early-stop an update when approx_kl > 1.5*target_kl; "
                                           "ppo_kl: the KL target d_targ of the adaptive penalty (default 0.01)")
    kl_coef: float = option(1.0, "ppo_kl: initial KL-penalty coefficient (halved/doubled around target_kl)")

    # ---- trpo / npg (target_kl is the trust-region radius delta, default 0.01)
    cg_iters: int = option(10, "trpo/npg: conjugate-gradient iterations for F^-1 g")
    cg_damping: float = option(0.1, "trpo/npg: damping added to the Fisher-vector product")
    line_search_shrink: float = option(0.8, "trpo: backtracking factor of the line search")
    line_search_max_iter: int = option(10, "trpo: backtracking steps before the update is rejected")
    critic_lr: float | None = option(None, "trpo/npg: Adam lr of the critic (null: lr); the critic takes n_epochs "
                                           "passes of minibatch_size rows per rollout")

    # ---- off-policy: dqn, ddpg, td3, sac (minibatch_size is the replay batch; n_steps is unused)
    buffer_size: int = option(1_000_000, "off-policy: replay buffer capacity (transitions)")
    learning_starts: int = option(100, "off-policy: env steps collected (at random) before the first update")
    train_freq: int = option(1, "off-policy: vector-env steps between update phases")
    gradient_steps: int = option(1, "off-policy: gradient steps per update phase")
    tau: float = option(0.005, "off-policy: Polyak coefficient of the target networks (1: hard copy)")
    target_update_interval: int = option(1, "off-policy: gradient steps between target-network updates")
    double_q: bool = option(False, "dqn: double-DQN target (online net picks the action, target net values it)")
    exploration_initial_eps: float = option(1.0, "dqn: initial epsilon of epsilon-greedy")
    exploration_final_eps: float = option(0.05, "dqn: final epsilon")
    exploration_fraction: float = option(0.1, "dqn: fraction of total_env_steps over which epsilon decays")
    action_noise: float = option(0.1, "ddpg/td3: std of the Gaussian exploration noise, in [-1, 1] action units")
    policy_delay: int = option(2, "td3: critic updates per actor (and target) update (ddpg: 1)")
    target_policy_noise: float = option(0.2, "td3: std of the target policy smoothing noise")
    target_noise_clip: float = option(0.5, "td3: clip of the target policy smoothing noise")
    sac_alpha: float | None = option(None, "sac: fixed entropy temperature (null: learned, automatic)")
    init_alpha: float = option(1.0, "sac: initial temperature when it is learned")
    target_entropy: float | None = option(None, "sac: entropy target of the automatic temperature (null: -dim(A))")
    log_every: int = option(1000, "off-policy: env steps between metrics rows")

    # ---- evaluation, logging, checkpoints
    eval_every: int = option(10_000, "evaluate every this many env steps (0: only at the end)")
    eval_episodes: int = option(10, "deterministic episodes per evaluation, on a separate eval env")
    solve_threshold: float | None = option(None, "eval mean return that counts as solved (summary: steps to it)")
    stop_on_solve: bool = option(False, "stop training at the first evaluation >= solve_threshold")
    checkpoint_every: int = option(50_000, "save a resumable checkpoint every this many env steps (0: final only)")
    keep_checkpoints: int = option(2, "periodic checkpoints kept on disk (the newest)")
    tensorboard: bool = option(True, "also log to TensorBoard (when installed)")
    progress: bool = option(True, "show a tqdm progress bar")
    plot: bool = option(True, "write learning_curve.png at the end")

    # ---- evaluation of a saved agent
    eval_only: bool = option(False, "evaluate `checkpoint` for eval_episodes episodes; no training")
    checkpoint: str | None = option(None, "checkpoint file or run directory to evaluate (eval_only)")

    def __post_init__(self) -> None:
        check(bool(self.env_id.strip()), "env_id must not be empty")
        check_positive(self, "total_env_steps", "num_envs", "n_steps", "n_epochs", "torch_threads",
                       "eval_episodes", "lr", "adam_eps", "keep_checkpoints")
        check_positive(self, "minibatch_size", "eval_every", "checkpoint_every", "vf_coef", "ent_coef",
                       "clip_obs", "clip_reward", allow_zero=True)
        check(self.lr <= 3.4028234663852886e38, f"lr must be a finite number within float32's range, got {self.lr!r}")
        check_range(self, "gamma", 0.0, 1.0)
        check_range(self, "lam", 0.0, 1.0)
        check(self.clip_eps > 0, f"clip_eps must be > 0, got {self.clip_eps!r}")
        check(len(self.hidden_sizes) > 0 and all(h > 0 for h in self.hidden_sizes),
              f"hidden_sizes must be a non-empty list of positive widths, got {self.hidden_sizes!r}")
        for name in ("value_clip_eps", "max_grad_norm", "target_kl"):
            value = getattr(self, name)
            check(value is None or value > 0, f"{name} must be > 0 or null, got {value!r}")
        check(self.kl_coef >= 0, f"kl_coef must be >= 0, got {self.kl_coef!r}")
        check(not self.stop_on_solve or self.solve_threshold is not None,
              "stop_on_solve needs solve_threshold")
        check_positive(self, "cg_iters", "line_search_max_iter", "buffer_size", "train_freq", "gradient_steps",
                       "target_update_interval", "policy_delay", "log_every", "init_alpha")
        check_positive(self, "learning_starts", "cg_damping", "action_noise", "target_policy_noise",
                       "target_noise_clip", allow_zero=True)
        check(0.0 < self.line_search_shrink < 1.0, f"line_search_shrink must be in (0, 1), got {self.line_search_shrink!r}")
        check(0.0 < self.tau <= 1.0, f"tau must be in (0, 1], got {self.tau!r}")
        for name in ("exploration_initial_eps", "exploration_final_eps", "exploration_fraction"):
            check_range(self, name, 0.0, 1.0)
        check(self.critic_lr is None or self.critic_lr > 0, f"critic_lr must be > 0 or null, got {self.critic_lr!r}")
        check(self.sac_alpha is None or self.sac_alpha >= 0, f"sac_alpha must be >= 0 or null, got {self.sac_alpha!r}")
        check(not (self.is_off_policy and (self.norm_obs or self.norm_reward)),
              f"{self.algo} takes raw observations and rewards: set norm_obs and norm_reward to false")
        check(not self.eval_only or self.checkpoint is not None,
              "eval_only needs checkpoint (a checkpoint file or a run directory)")

    # ---- derived values
    @property
    def batch_size(self) -> int:
        """Slots per rollout (real transitions are fewer by one per finished episode, see rollout)."""
        return self.num_envs * self.n_steps

    @property
    def has_critic(self) -> bool:
        return self.algo != "reinforce"

    @property
    def is_off_policy(self) -> bool:
        return self.algo in OFF_POLICY

    @property
    def max_kl(self) -> float:
        """trpo/npg's trust-region radius delta: target_kl, or 0.01 (Schulman et al. 2015) when not given."""
        return 0.01 if self.target_kl is None else self.target_kl

    @property
    def penalty_target_kl(self) -> float:
        """ppo_kl's d_targ: target_kl, or PPO paper's 0.01 when not given."""
        return 0.01 if self.target_kl is None else self.target_kl
