# Taxi-v4 (500 states): exact DP, TD(0)/MC evaluation of the optimal policy, Q-learning and SARSA with
# epsilon-greedy exploration decaying to 0 (Q = 0 is not optimistic here: a drop-off pays +20).
env_id: Taxi-v4
gamma: 0.99
eval_policy: optimal
eval_episodes: 3000
record_at: [10, 30, 100, 300, 1000, 3000]
control_episodes: 3000
max_episode_steps: 200
alpha: 0.5
epsilon_start: 1.0
epsilon_end: 0.0
epsilon_decay_episodes: 2000
output_dir: runs/tabular/taxi
