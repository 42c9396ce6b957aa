# A tiny base model for the CLI tests (paths are given as flags).
arch: llama
hidden_size: 32
num_layers: 2
num_heads: 2
intermediate_size: 64
max_position_embeddings: 64
max_length: 48
batch_size: 16
max_steps: 4
lr: 3.0e-3
log_every: 2
tensorboard: false
