# PPO with the adaptive KL penalty (PPO paper sec. 4; the seed notes' first PPO variant) on CartPole-v1:
# maximise E[r A - kl_coef KL(pi_old || pi)], kl_coef halved / doubled when the KL of the
# updated policy is below target_kl / 1.5 / above target_kl * 1.5.
env_id: CartPole-v1
algo: ppo_kl
total_env_steps: 100000
num_envs: 16
vectorization: vector_entry_point
n_steps: 32
gamma: 0.98
lam: 0.8
lr: 0.002
lr_schedule: linear
n_epochs: 15
minibatch_size: 512
target_kl: 0.01
kl_coef: 1.0
eval_every: 8192
eval_episodes: 10
solve_threshold: 475
checkpoint_every: 50000
