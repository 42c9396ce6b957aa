# A few SFT steps on a tiny model for the CLI tests (paths are given as flags).
batch_size: 8
max_steps: 4
lr: 3.0e-3
lr_scheduler: constant
log_every: 2
save_every: 2
max_length: 48
tensorboard: false
