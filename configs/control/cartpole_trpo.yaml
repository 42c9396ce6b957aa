# TRPO on CartPole-v1 (Schulman et al. 2015): KL radius 0.01 on the exact KL between the old and new action
# distributions at the rollout's states, 15 conjugate-gradient steps on its Fisher-vector products, backtracking
# line search; the critic takes 20 Adam passes of 512-row minibatches per rollout (rl-zoo's sb3-contrib settings:
# 2 envs x 512 steps, GAE 0.98, damping 1e-3, batch_size 512 = 40 critic steps per rollout).
# Target: deterministic eval mean >= 475 within 100k env steps. Measured 2026-12-15 (eval every 5000, 1 thread,
# load ~3): reached at 10052 / 5995 / 5975 env steps on seeds 1 / 2 / 3, and 30383 / 20254 / 30406 on seeds
# 4 / 5 / 6 (the first evaluation comes after the 6th rollout: the native vector env's reset steps are not
# counted, so 5 rollouts hold < 5000 transitions). Whether the first evaluation passes is close to a coin flip
# here, as for sb3-contrib (5120 / 5120 / 25600 on seeds 1-3). Before the batched critic values (same algorithm,
# other float rounding): 5984 / 5996 / 5973 on seeds 1-3. Ablations on seeds 1-3 before that change: 1024-row
# critic minibatches on the k3 estimate's empirical Fisher 15103 / 15154 / 15130, on the exact KL
# 25321 / 15135 / 30439; 512-row minibatches on the k3 estimate 15111 / 5987 / 5990.
# Autoreset: CartPole's native vector env is NEXT_STEP only (gymnasium 1.4: fixed in its metadata, no constructor
# argument); SAME_STEP needs SyncVectorEnv (`vectorization: sync`), where every step is a transition as in SB3.
# Same protocol, benchmarks/control_vs_sb3.py --algos trpo --seeds 1 2 3, 2026-12-15 11:46-11:48 UTC, under load
# 2.5-3: this file (native) 10052 / 5995 / 5975 env steps (6144 env calls at the first evaluation), 2.66 / 1.54 /
# 1.75 s vs sb3-contrib 25600 / 5120 / 5120, 13.66 / 3.78 / 2.32 s: medians 1.17x env steps, 0.46x wall clock;
# with `sync`: 20480 / 20480 / 15360 env steps, 6.76 / 5.04 / 3.70 s (2.17x sb3's median 2.32 s in that run):
# the same per-step cost (0.24-0.33 ms), but no seed passed the first evaluation, so native stays.
# After the cheaper rollout step (bit-identical: the same env steps), benchmarks/control_vs_sb3.py --algos dqn trpo
# --seeds 1 2 3 (13:58-14:01 UTC, load ~6, under load): ours 3.39 / 2.16 / 1.69 s, sb3-contrib 16.08 / 3.05 / 3.43 s:
# medians 1.17x env steps, 0.63x wall clock; per env call ours is 0.5-0.6x sb3-contrib's, so 0.5x needs the first
# evaluation to pass after 5 rollouts, and here it comes after the 6th (sync: re-checked, 20480 / 20480 / 15360 still).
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
