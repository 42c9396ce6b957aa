# Supervised fine-tuning of the base model on prompt/completion demonstrations (loss on completions only).
#   rlhf sft --config configs/sentiment/sft.yaml
output_dir: runs/sentiment/sft
seed: 0
model: runs/sentiment/base
train_data: runs/sentiment/task/sft_train.jsonl
eval_data: runs/sentiment/task/sft_test.jsonl
format: prompt_completion
completion_only_loss: true
max_length: 64
truncation: truncate
batch_size: 32
max_steps: 300
lr: 1.0e-3
weight_decay: 0.01
lr_scheduler: cosine
warmup_ratio: 0.05
max_grad_norm: 1.0
eval_every: 100
save_every: 100
log_every: 25
