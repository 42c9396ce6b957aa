# configs/sentiment/reward.yaml on the fluent chain (sft_long.yaml -> preferences_long.yaml -> reward_long.yaml): only the
# models, pairs and output directory differ.
#   rlhf reward --config configs/sentiment/reward_long.yaml
output_dir: runs/sentiment/reward_long
seed: 0
model: runs/sentiment/sft_long
train_data: runs/sentiment/preferences_long/train.jsonl
eval_data: runs/sentiment/preferences_long/test.jsonl
gold_eval_data: runs/sentiment/preferences_long/gold_eval.jsonl
max_length: 96
truncation: truncate
margin: 0.0
center_coef: 0.01
batch_size: 32
group_by_length: true
padding_side: right
num_epochs: 1
max_steps: 0
lr: 1.0e-3
weight_decay: 0.0
lr_scheduler: cosine
warmup_ratio: 0.05
max_grad_norm: 1.0
eval_every: 250
save_every: 0
log_every: 50
eval_batch_size: 128
