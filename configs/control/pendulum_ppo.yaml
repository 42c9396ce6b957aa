# PPO on Pendulum-v1 (Box actions, diagonal Gaussian): observation and reward normalisation,
# 4 envs x 1024 steps, gamma 0.9, GAE 0.95, 10 epochs of minibatches of 256, lr 1e-3 annealed
# linearly (constant lr with minibatches of 64 solved early, then collapsed its entropy and regressed).
# Target: deterministic eval mean >= -200. Measured 2026-12-15 16:03 UTC (commit c8d6a6e, `rlhf control --config
# configs/control/pendulum_ppo.yaml --seed S --stop_on_solve true --eval_every 10000`, 1 thread): seeds 1 and 2
# first reach it at 73728 env steps (-192.6, -176.5), seed 3 at 180224 (-149.1; -231 at 172k).
# (An earlier measurement, with the rollout's actions and values from per-step torch forwards, which round
# differently: 73728 / 73728 / 253952.)
env_id: Pendulum-v1
algo: ppo
total_env_steps: 300000
num_envs: 4
n_steps: 1024
norm_obs: true
norm_reward: true
gamma: 0.9
lam: 0.95
lr: 0.001
lr_schedule: linear
n_epochs: 10
minibatch_size: 256
clip_eps: 0.2
ent_coef: 0.0
log_std_init: 0.0
eval_every: 20000
eval_episodes: 10
solve_threshold: -200
checkpoint_every: 100000
