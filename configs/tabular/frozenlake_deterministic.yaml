# FrozenLake 4x4 without slipping: SARSA and Q-learning find the optimal greedy policy from samples.
# The only reward is 1 at the goal, so Q = 1 is optimistic: no random actions are needed (epsilon 0),
# every untried action looks best until tried (Sutton & Barto 2018, sec. 2.6).
env_id: FrozenLake-v1
is_slippery: false
gamma: 0.99
eval_policy: uniform
eval_episodes: 3000
record_at: [10, 30, 100, 300, 1000, 3000]
control_episodes: 200
max_episode_steps: 100
alpha: 0.5
epsilon_start: 0.0
epsilon_end: 0.0
q_init: 1.0
output_dir: runs/tabular/frozenlake_deterministic
