# CQL (Kumar et al. 2020) on the CartPole medium/random mixture: DQN target plus cql_alpha times
# logsumexp_a Q(s, a) - Q(s, a_data); the policy is greedy in Q.
mode: train
algo: cql
env_id: CartPole-v1
datasets_dir: runs/offline/datasets
dataset: cartpole/medium-random-v0
steps: 6000
batch_size: 256
lr: 0.0003
hidden_sizes: [64, 64]
gamma: 0.99
tau: 0.01
cql_alpha: 1.0
eval_every: 2000
eval_episodes: 20
output_dir: runs/offline/cql
