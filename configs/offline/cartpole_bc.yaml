# Behaviour cloning on the CartPole medium/random mixture (record it with cartpole_collect.yaml first).
mode: train
algo: bc
env_id: CartPole-v1
datasets_dir: runs/offline/datasets
dataset: cartpole/medium-random-v0
steps: 6000
batch_size: 256
lr: 0.0003
hidden_sizes: [64, 64]
eval_every: 2000
eval_episodes: 20
output_dir: runs/offline/bc
