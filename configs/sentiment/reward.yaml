# Bradley-Terry reward model for the sentiment task: the SFT model's transformer plus a scalar head read at the
# last real token (the EOS after the response), trained on the simulated-annotator pairs of `rlhf preferences`.
# Reports held-out pair accuracy (vs eval/bayes_accuracy, the ceiling) and eval/gold_pearson, the correlation
# with the gold judge on fresh SFT samples. One epoch over the ~24k pairs (750 steps), length-grouped batches.
# Saved as AutoModelForSequenceClassification(num_labels=1).
#   .venv/bin/python -m cli.main reward --config configs/sentiment/reward.yaml
output_dir: runs/sentiment/reward
seed: 0
model: runs/sentiment/sft
train_data: runs/sentiment/preferences/train.jsonl
eval_data: runs/sentiment/preferences/test.jsonl
gold_eval_data: runs/sentiment/preferences/gold_eval.jsonl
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
