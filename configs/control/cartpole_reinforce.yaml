# Plain REINFORCE with reward-to-go on CartPole-v1 (seed notes sec. 2.4): no critic, no baseline,
# one gradient step per batch. Steps of episodes still running at the end of a rollout are left out.
env_id: CartPole-v1
algo: reinforce
total_env_steps: 300000
num_envs: 8
vectorization: vector_entry_point
n_steps: 500
gamma: 0.99
lr: 0.002
n_epochs: 1
minibatch_size: 0
normalize_advantages: false
max_grad_norm: null
eval_every: 10000
eval_episodes: 10
solve_threshold: 475
checkpoint_every: 100000
