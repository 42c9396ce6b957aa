# DPO from the fluent SFT model (sft_long.yaml) on its own preference pairs (preferences_long.yaml): dpo.yaml's
# loss and schedule, only the starting model and the pairs differ. dpo.yaml starts from the 4-minute SFT model,
# whose samples are only ~2/3 grammatical to begin with; from this one DPO can raise the gold score while the
# grammar still accepts >= 90% of its completions.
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
lr: 3.0e-5
lr_scheduler: linear
warmup_ratio: 0.1
max_grad_norm: 1.0
eval_every: 25
save_every: 25
log_every: 10
max_eval_pairs: 1000
