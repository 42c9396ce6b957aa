# CliffWalking-v1: every step costs -1, so Q = 0 is optimistic and SARSA and Q-learning with epsilon 0
# both find the optimal path along the cliff. (With a fixed epsilon = 0.1, SARSA instead learns the safe
# path away from the cliff: Sutton & Barto 2018, example 6.6; set epsilon_start/epsilon_end to 0.1.)
env_id: CliffWalking-v1
gamma: 0.99
eval_policy: uniform
eval_episodes: 1000
record_at: [10, 30, 100, 300, 1000]
control_episodes: 200
max_episode_steps: 100
alpha: 0.5
epsilon_start: 0.0
epsilon_end: 0.0
q_init: 0.0
output_dir: runs/tabular/cliffwalking
