# DPO from the fluent SFT model (sft_long.yaml) on its own preference pairs (preferences_long.yaml): dpo.yaml's
# loss and schedule with lr 1e-4 (at dpo.yaml's 3e-5 this sharper model barely moves: gold +0.05 at KL 0.08 after
# 200 steps). Measured on 200 RL test prompts x 2 samples (2026-12-22, README "The fluent recipe"): the gold
# score rises by +0.515 at KL 0.58 with 99% of completions grammatical at temperature 0.7 (SFT: 98%), and by +0.314
# at KL 0.45 with 89% at temperature 1 (SFT: 92%). Before the task's lexicon change of 2026-12-15: +0.43 at KL 0.85
# with 90% at temperature 0.7; lr 3e-4 reached gold +0.74 at KL 6 with only 36-46% grammatical.
#   rlhf dpo --config configs/sentiment/dpo_long.yaml
#   rlhf evaluate --models runs/sentiment/sft_long,runs/sentiment/dpo_long/models/step-0000050,... (see docs)
output_dir: runs/sentiment/dpo_long
seed: 0
model: runs/sentiment/sft_long
train_data: runs/sentiment/preferences_long/train.jsonl
eval_data: runs/sentiment/preferences_long/test.jsonl
max_length: 96
truncation: truncate
loss_type: sigmoid
beta: 0.1
label_smoothing: 0.0
precompute_ref: true
batch_size: 32
max_steps: 200
num_epochs: 1
lr: 1.0e-4
lr_scheduler: linear
warmup_ratio: 0.1
max_grad_norm: 1.0
eval_every: 25
save_every: 25
log_every: 10
max_eval_pairs: 1000
