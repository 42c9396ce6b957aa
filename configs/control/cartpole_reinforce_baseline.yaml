# REINFORCE with a learned value baseline on CartPole-v1 (seed notes sec. 2.5): A = G - V(s),
# G the reward-to-go (bootstrapped only where an episode was cut, not where it ended).
env_id: CartPole-v1
algo: reinforce_baseline
total_env_steps: 300000
num_envs: 8
vectorization: vector_entry_point
n_steps: 256
gamma: 0.99
lr: 0.002
n_epochs: 1
minibatch_size: 0
normalize_advantages: true
vf_coef: 0.5
max_grad_norm: 0.5
eval_every: 10000
eval_episodes: 10
solve_threshold: 475
checkpoint_every: 100000
