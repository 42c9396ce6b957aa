# The base model: a tiny Llama (4 layers, width 128, ~1.1M parameters) trained from scratch on the
# task corpus with the full LM loss (1500 steps of 32 documents, about 2.4 epochs). About 2 minutes of CPU.
#   rlhf pretrain --config configs/sentiment/pretrain.yaml
output_dir: runs/sentiment/base
seed: 0
tokenizer: runs/sentiment/task/tokenizer
train_data: runs/sentiment/task/corpus_train.jsonl
eval_data: runs/sentiment/task/corpus_test.jsonl
format: text
arch: llama
hidden_size: 128
num_layers: 4
num_heads: 4
intermediate_size: 512
max_position_embeddings: 128
max_length: 64
truncation: truncate
batch_size: 32
max_steps: 1500
lr: 2.0e-3
weight_decay: 0.01
lr_scheduler: cosine
warmup_ratio: 0.03
max_grad_norm: 1.0
eval_every: 500
save_every: 500
log_every: 50
