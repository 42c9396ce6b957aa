# IQL (Kostrikov et al. 2022) on the CartPole medium/random mixture: expectile 0.7 value, twin Q on
# r + gamma V(s'), advantage-weighted policy extraction with exp(3 A) capped at 100.
mode: train
algo: iql
env_id: CartPole-v1
datasets_dir: runs/offline/datasets
dataset: cartpole/medium-random-v0
steps: 6000
batch_size: 256
lr: 0.0003
hidden_sizes: [64, 64]
gamma: 0.99
tau: 0.01
expectile: 0.7
inverse_temperature: 3.0
max_weight: 100.0
eval_every: 2000
eval_episodes: 20
output_dir: runs/offline/iql
