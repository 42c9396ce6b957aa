# `make demo`: the whole story on the embedded sentiment task in one run directory, in about 5 minutes of CPU on
# 2 cores (see the measured figures below): task -> base model -> SFT -> preference pairs -> reward model -> PPO and DPO -> evaluation -> report.
#   .venv/bin/rlhf pipeline --config configs/sentiment/pipeline.yaml --output_dir runs/demo --resume
# Each section is that stage's own config (configs/sentiment/<stage>.yaml, `rlhf <stage> --help`); the paths
# between stages are derived from output_dir. The schedules are shorter than the stage configs' (fewer
# pretraining steps, a quarter of the preference prompts, higher DPO/PPO learning rates for fewer steps) so the
# whole demo fits its time budget. A second `make demo` skips every finished stage; changing a section re-runs
# that stage and what depends on it. RLOO / GRPO: add --run_rloo true / --run_grpo true.
# Idle, fresh clone, this file as it is (2026-12-15, commit d6fddcb): install 80 s, pipeline 4 min 39 s, CPU s
# base 98, sft 21, prefs 9, reward 46, ppo 55, dpo 29, eval 15 (273 in all); SFT 72% grammatical at T=1; PPO
# +0.587 gold at KL 1.41, 85% grammatical; DPO +0.603 at KL 2.62, 70%; reward model 0.805 vs Bayes 0.907,
# Pearson with gold 0.876. The figures below are the steps that led here (measured under load).
# Measured on 2026-12-15 with this file (a fresh run, then --resume after ppo.max_steps 30 -> 20; machine under
# load 4-6): CPU s base 108, sft 25, prefs 9, reward 49, ppo 62, dpo 27, eval 23, all stages 303 (wall 486).
# Evaluation at temperature 1 (report.md): SFT 72% grammatical (was 54%); PPO gold +0.69 over SFT at KL 1.6,
# 59% grammatical (was +0.50 at KL 2.9); DPO +0.64 at KL 2.5, 53% grammatical (was +0.31 at KL 0.75); reward
# model held-out accuracy 0.840 against a Bayes ceiling of 0.890 (was 0.770 / 0.894), Pearson with gold 0.955.
# What moved them: 1500 pretraining + 300 SFT steps (was 1000 + 200) on the task's polarity-marked lexicon
# (rlhf/tasks/sentiment.py), and all 6 pairs of each prompt's 4 completions (pairing: all: 6k pairs from the
# same samples, one epoch). Not yet reached: 90% grammatical for SFT, PPO and DPO (with gold-only annotators
# PPO and DPO trade fluency for gold from KL ~1; with the fluent-preferring ones below they reach 85% / 70%),
# the reward model within 2 points of the ceiling.
# SFT fluency, 400 samples at T=1 x 3 sampling seeds from one trained model each, 1500 + 300 steps: the old
# task 0.56, this task 0.72; tried and not kept: sft lr 2e-3 0.67 and 3e-3 0.62 (vs 1e-3 0.72), 10% everyday
# text in the corpus 0.74 (within noise of 30%); on the old task, pretraining lr 5e-3 or the small lexicon alone
# did not move it (one sampling seed: 0.55-0.57 at 1000 + 200 steps, and no polarity dependence at all).
# Annotators who, like people, prefer fluent text (preferences.annotator_utility, rlhf/tasks/sentiment.py):
# they compare u = VADER gold + fluency_weight * [grammatical], because VADER alone scores "great great great"
# above a sentence, and annotators who see only it taught the reward model to trade fluency for gold (on the
# SFT pairs above they preferred the grammatical side of a grammaticality-discordant pair 48% of the time;
# u with weight 0.25 / 0.5 / 0.75 / 1.0: 60 / 69 / 77 / 84%, so 1.0). The reported gold stays VADER alone and
# the Bayes ceiling stays exact (the same P). Measured (same SFT model, a fresh run, load 2-3): PPO +0.59 gold
# at KL 1.4 with 85% grammatical (without: +0.69 at KL 1.6, 59%), DPO +0.60 at KL 2.6 with 70% (+0.64 at 2.5,
# 53%); neither trades fluency for score any more (report's fluency panel); the cost is the reward model:
# held-out accuracy 0.805 against a ceiling of 0.907 (was 0.840 / 0.890), Pearson with gold 0.876 (was 0.955;
# with u 0.823): it learns grammaticality only in part from 6k pairs. CPU s all stages 317 (prefs 10.5).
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
  max_steps: 1500
  lr: 2.0e-3
  weight_decay: 0.01
  warmup_ratio: 0.03
  eval_every: 250
  log_every: 25
  max_eval_examples: 500
sft:
  max_length: 64
  batch_size: 32
  max_steps: 300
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
  pairing: all  # all 6 pairs of the 4 completions: 3x the comparisons for the same sampling cost
  # annotators who, like people, prefer fluent text: u = gold + 1.0 * [grammatical] (see the header)
  annotator_utility: rlhf.tasks.sentiment:annotator_utility
  fluency_weight: 1.0
  max_new_tokens: 32
reward:
  max_length: 96
  center_coef: 0.01
  batch_size: 32
  num_epochs: 1
  lr: 1.0e-3
  warmup_ratio: 0.05
  eval_every: 25
  log_every: 5
ppo:
  max_steps: 20  # was 30: gold is +0.77 by step 20 (runs/h16/full), and the demo needs the 30 s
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
  max_steps: 64  # 2k of the 6k pairs, as many steps as before pairing: all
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
