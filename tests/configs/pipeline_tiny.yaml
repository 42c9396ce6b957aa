# The whole pipeline on a tiny world, for CI (tests/rlhf/test_pipeline.py, tests/cli/test_pipeline_cli.py):
# a 1-layer model and a few steps per stage, so every stage runs and writes its outputs in seconds.
# Paths between stages are derived from output_dir (given by the test).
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
  max_steps: 3
  batch_size: 16
  max_eval_examples: 8
  log_every: 1
  tensorboard: false
sft:
  max_steps: 3
  batch_size: 16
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
  max_steps: 3
  batch_size: 8
  max_length: 48
  log_every: 1
  tensorboard: false
ppo:
  max_steps: 2
  batch_size: 4
  minibatch_size: 4
  ppo_epochs: 1
  max_new_tokens: 8
  num_eval_prompts: 4
  save_every: 1
  gold_judge: rlhf.tasks.sentiment:gold_judge
  tensorboard: false
dpo:
  max_steps: 2
  batch_size: 4
  max_length: 48
  save_every: 1
  log_every: 1
  tensorboard: false
evaluate:
  max_prompts: 6
  max_new_tokens: 8
  batch_size: 16
  num_shown: 3
