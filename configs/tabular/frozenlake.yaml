# Slippery FrozenLake 4x4: exact DP, then MC / TD(0) evaluation of the optimal policy against its exact
# values (error vs episodes), and SARSA / Q-learning from samples.
env_id: FrozenLake-v1
is_slippery: true
gamma: 0.99
eval_policy: optimal
eval_episodes: 10000
record_at: [10, 30, 100, 300, 1000, 3000, 10000]
control_episodes: 5000
max_episode_steps: 100
alpha: 0.1
epsilon_start: 1.0
epsilon_end: 0.05
epsilon_decay_episodes: 4000
output_dir: runs/tabular/frozenlake
