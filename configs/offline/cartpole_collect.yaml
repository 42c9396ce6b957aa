# Record the medium/random mixture on CartPole-v1 from the project's own agents (docs/tabular_offline.md):
#   rlhf control --config configs/control/cartpole_ppo.yaml --total_env_steps 16384 --output_dir runs/offline/ppo_medium
#   rlhf offline --config configs/offline/cartpole_collect.yaml
# The medium PPO policy acts by sampling from pi, as it did in training; random is uniform.
mode: collect
env_id: CartPole-v1
sources: [runs/offline/ppo_medium, random]
source_episodes: [100, 500]
sample_actions: true
datasets_dir: runs/offline/datasets
dataset: cartpole/medium-random-v0
output_dir: runs/offline/collect_medium_random
