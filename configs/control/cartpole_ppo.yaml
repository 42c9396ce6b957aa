# PPO (clipped) on CartPole-v1, tuned for wall-clock: gymnasium's native batched CartPole (16 envs),
# rollouts of 16 x 32 = 512 steps, 15 epochs of full-batch (512) gradient steps -- 3/8 of the
# gradient steps per sample of rl-zoo's 8 x 32 / 20 epochs / batch 256, at a similar sample efficiency.
# Target: deterministic eval mean >= 475 within 100k env steps.
env_id: CartPole-v1
algo: ppo
total_env_steps: 100000
num_envs: 16
vectorization: vector_entry_point
n_steps: 32
gamma: 0.98
lam: 0.8
lr: 0.002
lr_schedule: linear
clip_eps: 0.2
clip_schedule: linear
n_epochs: 15
minibatch_size: 512
ent_coef: 0.0
normalize_advantages: true
eval_every: 8192
eval_episodes: 10
solve_threshold: 475
checkpoint_every: 50000
