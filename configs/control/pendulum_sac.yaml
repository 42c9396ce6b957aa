# SAC on Pendulum-v1 (Haarnoja et al. 2018): squashed Gaussian policy, twin critics, learned temperature
# (target entropy -1), one gradient step per env step, lr 1e-3 (rl-zoo), Polyak 0.005.
# Target: deterministic eval mean >= -200 within 20k env steps. Measured 2026-12-15 (eval every 1000): reached
# at 4000 / 3000 / 4000 env steps on seeds 1 / 2 / 3.
env_id: Pendulum-v1
algo: sac
total_env_steps: 20000
num_envs: 1
hidden_sizes: [64, 64]
activation: relu
lr: 0.001
gamma: 0.99
minibatch_size: 256
learning_starts: 100
train_freq: 1
gradient_steps: 1
tau: 0.005
max_grad_norm: null
eval_every: 1000
eval_episodes: 10
solve_threshold: -200
checkpoint_every: 10000
log_every: 1000
