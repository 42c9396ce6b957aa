# The embedded sentiment task: grammar-generated corpus, demonstrations, RL prompts and tokenizer.
#   rlhf task --config configs/sentiment/task.yaml
name: sentiment
output_dir: runs/sentiment/task
seed: 0
n_corpus: 20000
n_sft_train: 4000
n_sft_test: 500
n_rl_train: 1000
n_rl_test: 200
