# DPO on the sentiment task: the SFT policy (runs/sentiment/sft), its starting weights as the reference, trained on
# the gold-labelled preference pairs of `rlhf preferences` (runs/sentiment/preferences). Reference log-probs are
# precomputed once, by the policy itself before its first update (no second model); the policy is saved every save_every steps in models/step-NNNNNNN for `rlhf evaluate`.
#   .venv/bin/python -m cli.main dpo --config configs/sentiment/dpo.yaml --threads 1
# Measured (200 held-out prompts x 2 samples at temperature 1, KL to SFT in nats) on the chain these configs
# build: gold +0.023 (SFT) -> +0.146 at KL 0.06 after 200 steps, grammatical 0.54 (SFT 0.53). This SFT model is
# only about half grammatical to begin with (see sft_long.yaml); from the fluent one, dpo_long.yaml. Longer or
# hotter runs reach a higher gold score at KL ~4, where the policy writes positive words into contrast clauses
# ("enjoyed it , but it was excellent .") and grammaticality falls to ~0.35: the gold judge cannot see coherence.
output_dir: runs/sentiment/dpo
seed: 0
model: runs/sentiment/sft
train_data: runs/sentiment/preferences/train.jsonl
eval_data: runs/sentiment/preferences/test.jsonl
max_length: 96
truncation: truncate
loss_type: sigmoid
beta: 0.1
label_smoothing: 0.0
precompute_ref: true
batch_size: 32
max_steps: 200
num_epochs: 1
lr: 3.0e-5
lr_scheduler: linear
warmup_ratio: 0.1
max_grad_norm: 1.0
eval_every: 25
save_every: 25
log_every: 10
max_eval_pairs: 1000
