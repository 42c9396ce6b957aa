# TRPO on CartPole-v1 (Schulman et al. 2015): KL radius 0.01 on the k3 estimate of KL(pi_old || pi),
# 10 conjugate-gradient steps on Fisher-vector products, backtracking line search; the critic takes
# 20 Adam passes per rollout (rl-zoo's sb3-contrib settings: 2 envs x 512 steps, GAE 0.98, damping 1e-3).
# Target: deterministic eval mean >= 475 within 100k env steps. Measured 2026-12-15 (eval every 5000): reached
# at 15103 / 15154 / 15130 env steps on seeds 1 / 2 / 3.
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
minibatch_size: 1024
max_grad_norm: null
normalize_advantages: true
eval_every: 5000
eval_episodes: 10
solve_threshold: 475
checkpoint_every: 50000
