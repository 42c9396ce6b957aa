# Natural policy gradient on CartPole-v1 (Kakade 2001): the TRPO step without the line search.
# Measured 2026-12-15 (exact-KL Fisher, eval every 5000, stop at the first eval >= 475, 1 thread, load ~4.5):
# 35326 / 6008 / 10047 env steps on seeds 1 / 2 / 3; with 512-row critic minibatches (TRPO's choice)
# 11011 / 15092 / 10043, no clear difference, so this keeps 1024.
env_id: CartPole-v1
algo: npg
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
minibatch_size: 1024
max_grad_norm: null
eval_every: 5000
eval_episodes: 10
solve_threshold: 475
checkpoint_every: 50000
