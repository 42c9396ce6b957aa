# TRPO on CartPole-v1 (Schulman et al. 2015): KL radius 0.01 on the exact KL between the old and new action
# distributions at the rollout's states, 15 conjugate-gradient steps on its Fisher-vector products, backtracking
# line search; the critic takes 20 Adam passes of 512-row minibatches per rollout (rl-zoo's sb3-contrib settings:
# 2 envs x 512 steps, GAE 0.98, damping 1e-3, batch_size 512 = 40 critic steps per rollout).
# Target: deterministic eval mean >= 475 within 100k env steps. Measured 2026-12-15 (eval every 5000, 1 thread,
# load ~2.5): reached at the first evaluation, 5984 / 5996 / 5973 env steps on seeds 1 / 2 / 3 (the 6th rollout:
# reset steps of the native vector env are not counted, so 5 rollouts hold < 5000 transitions). Before, with
# 1024-row critic minibatches: 15103 / 15154 / 15130 on the k3 estimate's empirical Fisher, 25321 / 15135 / 30439
# on the exact KL; 512-row minibatches on the k3 estimate: 15111 / 5987 / 5990.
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
