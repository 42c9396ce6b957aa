# Tiny smoke run for tests and a quick demo (seconds): PPO on CartPole-v1, 2 envs.
env_id: CartPole-v1
algo: ppo
seed: 1
total_env_steps: 1024
num_envs: 2
n_steps: 64
n_epochs: 2
minibatch_size: 64
hidden_sizes: [16, 16]
eval_every: 512
eval_episodes: 2
checkpoint_every: 512
tensorboard: false
progress: false
