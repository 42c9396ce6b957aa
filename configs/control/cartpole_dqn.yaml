# DQN on CartPole-v1 (Mnih et al. 2015): Huber loss, a hard target copy before each burst of updates, epsilon
# from 1 to 0.04 over the first 8k env steps (rl-zoo: 16% of its 50k); bursts of 128 gradient steps every 256 env
# steps on a 256 x 256 network (rl-zoo's tuned schedule and network).
# Target: deterministic eval mean >= 475 within 100k env steps. Measured 2026-12-15 (eval every 5000, 1 thread,
# load ~3.5): reached at 25000 / 35000 / 35000 env steps on seeds 1 / 2 / 3 (40 / 74 / 85 s of training); with a
# 64 x 64 network 30000 / 55000 / 80000. SB3's DQN on rl-zoo's settings, same protocol: seed 1 at 10240 (27.9 s).
env_id: CartPole-v1
algo: dqn
total_env_steps: 100000
num_envs: 1
vectorization: vector_entry_point
hidden_sizes: [256, 256]
activation: relu
lr: 0.0023
gamma: 0.99
minibatch_size: 64
buffer_size: 100000
learning_starts: 1000
train_freq: 256
gradient_steps: 128
tau: 1.0
target_update_interval: 128
exploration_initial_eps: 1.0
exploration_final_eps: 0.04
exploration_fraction: 0.08
max_grad_norm: 10.0
eval_every: 5000
eval_episodes: 10
solve_threshold: 475
checkpoint_every: 50000
log_every: 1000
