# Tiny offline run for tests (seconds): a few gradient steps of small networks on a recorded data set.
mode: train
algo: iql
env_id: CartPole-v1
datasets_dir: runs/offline/datasets
dataset: cartpole/smoke-v0
steps: 50
batch_size: 32
hidden_sizes: [16, 16]
eval_every: 25
eval_episodes: 2
log_every: 25
output_dir: runs/offline/smoke
