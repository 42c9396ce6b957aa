# `make demo`: the whole story on the embedded sentiment task in one run directory, in about 10 minutes on
# 2 CPU cores: task -> base model -> SFT -> preference pairs -> reward model -> PPO and DPO -> evaluation -> report.
#   .venv/bin/rlhf pipeline --config configs/sentiment/pipeline.yaml --output_dir runs/demo --resume
# Each section is that stage's own config (configs/sentiment/<stage>.yaml, `rlhf <stage> --help`); the paths
# between stages are derived from output_dir. Schedules are shorter than the stage configs' so the whole demo
# fits its time budget. RLOO / GRPO: --run_rloo true / --run_grpo true.
output_dir: runs/demo
run_ppo: true
run_dpo: true
run_rloo: false
run_grpo: false
eval_intermediate: true
task:
  seed: 0
pretrain:
  max_length: 64
  batch_size: 32
  max_steps: 800
  lr: 2.0e-3
  weight_decay: 0.01
  warmup_ratio: 0.03
  eval_every: 200
  log_every: 25
  max_eval_examples: 500
sft:
  max_length: 64
  batch_size: 32
  max_steps: 200
  lr: 1.0e-3
  weight_decay: 0.01
  warmup_ratio: 0.05
  eval_every: 100
  log_every: 25
preferences:
  max_train_prompts: 1000
  max_test_prompts: 200
  max_gold_eval_prompts: 200
  max_new_tokens: 32
reward:
  num_epochs: 2
  eval_every: 20
  log_every: 5
ppo:
  max_steps: 40
  batch_size: 64
  max_new_tokens: 24
  eval_every: 10
  save_every: 10
  gold_judge: rlhf.tasks.sentiment:gold_judge
  grammar_check: rlhf.tasks.sentiment:grammatical_fraction
dpo:
  num_epochs: 1
  eval_every: 10
  save_every: 8
evaluate:
  max_prompts: 200
  max_new_tokens: 24
