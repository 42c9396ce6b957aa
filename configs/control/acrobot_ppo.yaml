# PPO on Acrobot-v1 (rl-zoo-like: 16 envs x 256 steps, gamma 0.99, GAE 0.94, 4 epochs, normalised obs).
# Target: deterministic eval mean >= -100 within 500k env steps.
env_id: Acrobot-v1
algo: ppo
total_env_steps: 500000
num_envs: 16
n_steps: 256
norm_obs: true
gamma: 0.99
lam: 0.94
lr: 0.0003
n_epochs: 4
minibatch_size: 256
clip_eps: 0.2
ent_coef: 0.0
eval_every: 20000
eval_episodes: 10
solve_threshold: -100
checkpoint_every: 100000
