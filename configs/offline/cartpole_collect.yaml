# Record the medium/random mixture on CartPole-v1 from the project's own agents (docs/tabular_offline.md):
#   rlhf control --config configs/control/cartpole_ppo.yaml --output_dir runs/offline/ppo \
#       --checkpoint_every 8192 --keep_checkpoints 100
#   rlhf offline --config configs/offline/cartpole_collect.yaml
# The medium policy is the PPO run's first periodic checkpoint after 16k env steps (deterministic return
# 132.6 in our run; check the file name in runs/offline/ppo/checkpoints); it acts by sampling from pi, as
# it did in training. random is uniform.
mode: collect
env_id: CartPole-v1
sources: [runs/offline/ppo/checkpoints/step_000016726.pt, random]
source_episodes: [100, 500]
sample_actions: true
datasets_dir: runs/offline/datasets
dataset: cartpole/medium-random-v0
output_dir: runs/offline/collect_medium_random
