# The whole pipeline on 2 processes (tests/distributed/test_distributed.py): tests/configs/pipeline_tiny.yaml's
# tiny world, with per-process batch sizes (a 1-process run with twice the batch sees the same data) and
# group_by_length off (the order is then a function of seed and epoch alone, not of the batch size).
run_ppo: true
run_dpo: true
task:
  n_corpus: 200
  n_sft_train: 48
  n_sft_test: 8
  n_rl_train: 16
  n_rl_test: 6
pretrain:
  hidden_size: 32
  num_layers: 1
  num_heads: 2
  intermediate_size: 64
  max_length: 48
  max_position_embeddings: 64
  max_steps: 2
  batch_size: 8
  max_eval_examples: 8
  log_every: 1
  tensorboard: false
sft:
  max_steps: 3
  batch_size: 4
  group_by_length: false
  lr: 0.002
  max_eval_examples: 8
  max_length: 48
  log_every: 1
  tensorboard: false
preferences:
  max_train_prompts: 16
  max_test_prompts: 6
  max_gold_eval_prompts: 6
  max_new_tokens: 10
reward:
  max_steps: 2
  batch_size: 4
  group_by_length: false
  max_length: 48
  log_every: 1
  tensorboard: false
ppo:
  max_steps: 2
  batch_size: 2
  minibatch_size: 2
  ppo_epochs: 1
  max_new_tokens: 8
  num_eval_prompts: 4
  save_every: 1
  target_kl: 100.0
  gold_judge: rlhf.tasks.sentiment:gold_judge
  tensorboard: false
dpo:
  max_steps: 2
  batch_size: 2
  group_by_length: false
  lr: 0.001
  max_length: 48
  save_every: 1
  log_every: 1
  tensorboard: false
evaluate:
  max_prompts: 6
  max_new_tokens: 8
  batch_size: 16
  num_shown: 3
