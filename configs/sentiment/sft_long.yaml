# The fluent SFT recipe: ten times the SFT steps of sft.yaml (3000 x 32 demonstrations at lr 2e-3) on 20,000
# demonstrations, about 4.5 minutes of CPU instead of 30 seconds. Why: the 4-minute recipe (pretrain.yaml +
# sft.yaml) learns the task's local grammar but not its long-range coherence: its next-word distribution after
# "the movie was great and the acting was" is the same as after "the movie was terrible and the acting was"
# (positive 0.24, negative 0.24, where the corpus has positive 0.5, negative 0), so half of its samples join
# clauses of opposite sentiment with "and" and the grammar rejects them. Trained this long, the model picks the
# dependency up (between steps 1500 and 2000, in two seeds; positive 0.57, negative 0.01 after "great"), and 90%
# of its samples at temperature 1 are grammatical (92% when re-measured on 2026-12-22). With 4,000 demonstrations the same schedule overfits (24
# epochs), hence the larger demonstration set. DPO starts from this model (dpo_long.yaml).
#   rlhf task --config configs/sentiment/task.yaml --n_sft_train 20000 --output_dir runs/sentiment/task_20k
#   rlhf sft --config configs/sentiment/sft_long.yaml
output_dir: runs/sentiment/sft_long
seed: 0
model: runs/sentiment/base
train_data: runs/sentiment/task_20k/sft_train.jsonl
eval_data: runs/sentiment/task_20k/sft_test.jsonl
format: prompt_completion
completion_only_loss: true
max_length: 64
truncation: truncate
batch_size: 32
max_steps: 3000
lr: 2.0e-3
weight_decay: 0.01
lr_scheduler: cosine
warmup_ratio: 0.05
max_grad_norm: 1.0
eval_every: 500
save_every: 500
log_every: 50
