# A2C on CartPole-v1 (seed notes sec. 2.6): synchronous actor-critic, GAE, one gradient step per
# short rollout of 8 envs.
env_id: CartPole-v1
algo: a2c
total_env_steps: 300000
num_envs: 8
vectorization: vector_entry_point
n_steps: 8
gamma: 0.99
lam: 1.0
lr: 0.0007
n_epochs: 1
minibatch_size: 0
normalize_advantages: false
vf_coef: 0.5
ent_coef: 0.0
max_grad_norm: 0.5
eval_every: 10000
eval_episodes: 10
solve_threshold: 475
checkpoint_every: 100000
