# `make demo`: the whole story on the embedded sentiment task in one run directory, in about 10 minutes on
# 2 CPU cores: task -> base model -> SFT -> preference pairs -> reward model -> PPO and DPO -> evaluation -> report.
#   .venv/bin/rlhf pipeline --config configs/sentiment/pipeline.yaml --output_dir runs/demo --resume
# Each section is that stage's own config (configs/sentiment/<stage>.yaml, `rlhf <stage> --help`); the paths
# between stages are derived from output_dir. The schedules are shorter than the stage configs' (fewer
# pretraining steps, a quarter of the preference prompts, higher DPO/PPO learning rates for fewer steps) so the
# whole demo fits its time budget. A second `make demo` skips every finished stage; changing a section re-runs
# that stage and what depends on it. RLOO / GRPO: add --run_rloo true / --run_grpo true.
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
  max_steps: 1000
  lr: 2.0e-3
  weight_decay: 0.01
  warmup_ratio: 0.03
  eval_every: 250
  log_every: 25
  max_eval_examples: 500
sft:
  max_length: 64
  batch_size: 32
  max_steps: 200
  lr: 1.0e-3
  weight_decay: 0.01
  warmup_ratio: 0.05
  eval_every: 50
  log_every: 10
preferences:
  max_train_prompts: 1000
  max_test_prompts: 200
  max_gold_eval_prompts: 200
  completions_per_prompt: 4
  max_new_tokens: 32
reward:
  max_length: 96
  center_coef: 0.01
  batch_size: 32
  num_epochs: 2
  lr: 1.0e-3
  warmup_ratio: 0.05
  eval_every: 25
  log_every: 5
ppo:
  max_steps: 30
  batch_size: 64
  lr: 5.0e-5
  max_new_tokens: 24
  num_eval_prompts: 100
  eval_every: 10
  save_every: 5
  gold_judge: rlhf.tasks.sentiment:gold_judge
  grammar_check: rlhf.tasks.sentiment:grammatical_fraction
dpo:
  max_length: 96
  beta: 0.1
  batch_size: 32
  num_epochs: 1
  lr: 3.0e-4
  warmup_ratio: 0.1
  eval_every: 10
  save_every: 16
  log_every: 5
rloo:
  max_steps: 30
  batch_size: 16
  num_samples_per_prompt: 4
  lr: 5.0e-5
  max_new_tokens: 24
  num_eval_prompts: 100
  eval_every: 10
  save_every: 5
  gold_judge: rlhf.tasks.sentiment:gold_judge
  grammar_check: rlhf.tasks.sentiment:grammatical_fraction
grpo:
  max_steps: 30
  batch_size: 16
  num_samples_per_prompt: 4
  lr: 5.0e-5
  max_new_tokens: 24
  num_eval_prompts: 100
  eval_every: 10
  save_every: 5
  gold_judge: rlhf.tasks.sentiment:gold_judge
  grammar_check: rlhf.tasks.sentiment:grammatical_fraction
evaluate:
  gold_judge: rlhf.tasks.sentiment:gold_judge
  grammar: rlhf.tasks.sentiment:grammatical_fraction
  max_prompts: 200
  samples_per_prompt: 2
  max_new_tokens: 24
  num_shown: 8
