# CliffWalking-v1: every step costs -1, so Q = 0 is optimistic and SARSA and Q-learning with epsilon 0
# both find the optimal path along the cliff. (With a fixed epsilon = 0.1, SARSA instead learns the safe
# path away from the cliff: Sutton & Barto 2018, example 6.6; set epsilon_start/epsilon_end to 0.1.)
env_id: CliffWalking-v1
gamma: 0.99
# no MC / TD(0) here: a uniform random walk takes thousands of steps to reach the goal (a fall only
# sends it back to the start), and the optimal policy is deterministic (one episode gives its exact value)
methods: [policy_evaluation, policy_iteration, value_iteration, sarsa, q_learning]
control_episodes: 200
max_episode_steps: 100
alpha: 0.5
epsilon_start: 0.0
epsilon_end: 0.0
q_init: 0.0
output_dir: runs/tabular/cliffwalking
