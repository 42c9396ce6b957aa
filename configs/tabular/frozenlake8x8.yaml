# Slippery FrozenLake 8x8: exact DP and the sample-based evaluation of the optimal policy.
env_id: FrozenLake8x8-v1
is_slippery: true
gamma: 0.99
methods: [policy_evaluation, policy_iteration, value_iteration, mc_first_visit, mc_every_visit, td0]
eval_policy: optimal
eval_episodes: 3000
record_at: [10, 30, 100, 300, 1000, 3000]
output_dir: runs/tabular/frozenlake8x8
