# TRPO on CartPole-v1 (Schulman et al. 2015): KL radius 0.01 on the exact KL between the old and new action
# distributions at the rollout's states, 15 conjugate-gradient steps on its Fisher-vector products, backtracking
# line search; the critic takes 20 Adam passes of 512-row minibatches per rollout (rl-zoo's sb3-contrib settings:
# 2 envs x 512 steps, GAE 0.98, damping 1e-3, batch_size 512 = 40 critic steps per rollout).
# Target: deterministic eval mean >= 475 within 100k env steps.
# Measured 2026-12-15 16:06-16:18 UTC on an idle machine (commit c8d6a6e, benchmarks/control_vs_sb3.py, all six
# algorithms, seeds 1 2 3, eval every 5000, 1 thread): reached at 5989 / 5996 / 5973 env steps (6144 env calls:
# the first evaluation comes after the 6th rollout, since the native vector env's reset steps are not counted
# and 5 rollouts hold < 5000 transitions), 0.58 / 0.57 / 0.57 s, against sb3-contrib's 25600 / 5120 / 5120 steps
# in 6.31 / 1.25 / 1.24 s: medians 1.17x env steps, 0.46x wall clock.
# Earlier figures (other float rounding: the rollout's actions then came from the torch forward, one row per
# step; the same algorithm): 10052 / 5995 / 5975 env steps on seeds 1-3 and 30383 / 20254 / 30406 on seeds 4-6,
# 0.63x wall clock. Whether the first evaluation passes is close to a coin flip here, as for sb3-contrib.
# Ablations on seeds 1-3 (before the batched critic values): 1024-row critic minibatches on the k3 estimate's
# empirical Fisher 15103 / 15154 / 15130, on the exact KL 25321 / 15135 / 30439; 512-row minibatches on the k3
# estimate 15111 / 5987 / 5990.
# Autoreset: CartPole's native vector env is NEXT_STEP only (gymnasium 1.4: fixed in its metadata, no constructor
# argument); SAME_STEP needs SyncVectorEnv (`vectorization: sync`), where every step is a transition as in SB3.
# With `sync` (11:46-11:48 UTC, under load): 20480 / 20480 / 15360 env steps, the same per-step cost, but no seed
# passed the first evaluation, so native stays.
env_id: CartPole-v1
algo: trpo
total_env_steps: 100000
num_envs: 2
vectorization: vector_entry_point
n_steps: 512
gamma: 0.99
lam: 0.98
target_kl: 0.01
cg_iters: 15
cg_damping: 0.001
critic_lr: 0.001
n_epochs: 20
minibatch_size: 512
max_grad_norm: null
normalize_advantages: true
eval_every: 5000
eval_episodes: 10
solve_threshold: 475
checkpoint_every: 50000
