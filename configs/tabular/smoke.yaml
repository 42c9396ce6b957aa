# Tiny run for tests and a quick look (seconds): every method on FrozenLake 4x4 without slipping.
env_id: FrozenLake-v1
is_slippery: false
eval_episodes: 50
record_at: [10, 50]
control_episodes: 50
q_init: 1.0
epsilon_start: 0.0
epsilon_end: 0.0
output_dir: runs/tabular/smoke
