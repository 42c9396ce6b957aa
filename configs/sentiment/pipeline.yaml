# `make demo`: the whole story on the embedded sentiment task in one run directory, in about 3 minutes of CPU on
# 2 cores (see the measured figures below): task -> base model -> SFT -> preference pairs -> reward model -> PPO and DPO -> evaluation -> report.
#   .venv/bin/rlhf pipeline --config configs/sentiment/pipeline.yaml --output_dir runs/demo --resume
# Each section is that stage's own config (configs/sentiment/<stage>.yaml, `rlhf <stage> --help`); the paths
# between stages are derived from output_dir. The schedules differ from the stage configs' (a 2-layer model,
# half of the preference prompts, higher DPO/PPO learning rates for fewer steps) so the whole demo fits its time
# budget. A second `make demo` skips every finished stage; changing a section re-runs that stage and what
# depends on it. RLOO / GRPO: add --run_rloo true / --run_grpo true.
# Since 2026-12-25 14:15 UTC: 8 completions a prompt (was 4), all 28 pairs of each labelled (56k training pairs);
# the reward model trains on them in batches of 128 pairs of whole prompts, each response run once
# (reward.group_responses), in about the time the 12k pairs took one by one; DPO takes each prompt's best of 8
# over its worst. From the same SFT model (runs/demo_w, 2 threads, idle; 200 x 2 samples at T=1, seed 0, then
# 200 x 8 at seed 1): reward model 0.851 / 0.898, gold Pearson 0.962 (was 0.833 / 0.891, 0.939); PPO +0.670 gold
# at KL 1.35 with 91.0% grammatical (seed 1: +0.664 at 1.41 with 91.0%); DPO +0.648 at KL 1.25 with 89.0% (seed
# 1: +0.605 at 1.27 with 83.6%): more gold than before (+0.488 at 0.82 with 89%), no more fluency. Stages prefs
# 11.8 s, reward 15.9, ppo 29.7, dpo 9.0, eval 8.1. DPO on these pairs with sft_weight 5, beta 0.35, lr 4e-4 or 24
# steps: 83-87% grammatical (seed 0). The reward model on these pairs one by one was not run: at the 1,058 pairs/s
# measured that way on the 12k pairs, its training alone would take about 53 s. A fresh clone of cdf4278 (14:18
# UTC, idle): make demo 4:38 with installation, pipeline 3:26 (task 3, base 82, sft 43, prefs 12, reward 14, ppo
# 30, dpo 9, eval 7 s), the figures above; 200 x 8 at seeds 1 / 2: PPO +0.664 / +0.693 with 91.0% / 91.7%, DPO
# +0.605 / +0.625 with 83.6% / 85.5%. a1f5e31 (this morning's file) in the same sitting: pipeline 3:26 (prefs 6,
# reward 13, ppo 33, dpo 9 s).
# Since the afternoon of 2026-12-25: dpo and reward batch pairs by their one-row width (another draw from the
# same SFT model and pairs), and preferences.train_temperature 1.15 (training pairs only; held-out pairs and
# gold-eval samples at 1): the SFT model's ungrammatical completions, the ones PPO drifts to, are ranked more
# often by the fluency-preferring annotators. The pipeline from the same SFT model (runs/demo_w, 2 threads, idle):
# PPO +0.656 gold at KL 1.37 with 90.75% grammatical (200 x 2 at T=1; 200 x 8 at seed 1: +0.643 at 1.35 with
# 92.2%); DPO +0.488 at 0.82 with 89%; reward model 0.833 / 0.891, gold Pearson 0.939 (its Pearson with the
# annotators' utility 0.885; that utility's own Pearson with gold is 0.90). Draws at train temperature 1.0 / 1.1
# / 1.2 / 1.3: PPO 86.8 / 89.2 / 85.8 / 91.2% grammatical, RM Pearson 0.961 / 0.936 / 0.940 / 0.925 (README):
# 1.15 is the best of five draws, and its margin is within the spread between draws. A fresh clone of ff61fc3
# (12:36 UTC, idle): make demo 4:38 with installation, pipeline 3:19 (task 3, base 87, sft 42, prefs 6, reward 13,
# ppo 29, dpo 8, eval 7 s), the same figures; 8a62364 in the same sitting: pipeline 3:42.
# Since 76f5f5f (2026-12-25): the sampler's decode step (the same tokens), faster data loading, PPO's update on
# the response positions only (its weights differ by rounding, the evaluation's figures do not). A fresh clone
# (10:57 UTC, idle): make demo 5:08 with installation, pipeline 3:45 (task 3, base 95, sft 47, prefs 7, reward
# 15, ppo 36, dpo 10, eval 8 s); de6a83f in the same sitting 3:52; the figures of the e47cdf6 draw below.
# Since e47cdf6 (2026-12-25): the last layer only where it is read (reward, SFT, DPO, PPO, the rollout prefill),
# the same arithmetic with other rounding, so another draw of every stage. A fresh clone (09:13 UTC, idle, a slow
# hour): make demo 5:35 with installation, pipeline 4:13 (task 3, base 95, sft 50, prefs 8, reward 23, ppo 44, dpo
# 10, eval 13 s); at T=1, 200 x 2 samples: SFT 91% grammatical; PPO +0.689 gold at KL 1.35 with 86.5%; DPO +0.515
# at 1.08 with 87%; reward model 0.832 / 0.891, Pearson 0.952. 200 x 8 at seeds 1 / 2: SFT 91.7 / 89.9%; PPO
# +0.683 / +0.727 with 86.8 / 87.2%; DPO +0.508 / +0.521 with 88.1 / 88.0%.
# Since 55452bc (2026-12-25): the sampler drops finished rows at an eighth of the batch, which gives rows other
# draws, so the pairs and everything after them are a new draw of this recipe. A fresh clone of 7d7113e (08:05
# UTC, idle): make demo 4:46 with installation, pipeline 3:38 (task 3, base 86, sft 44, prefs 7, reward 20, ppo 35,
# dpo 10, eval 8 s); at T=1, 200 x 2 samples: SFT 90.25% grammatical; PPO +0.715 gold at KL 1.45 with 90.0%; DPO
# +0.563 at 0.85 with 90.75%; reward model 0.856 / 0.897, Pearson 0.953. 200 x 8 at seeds 1 / 2: SFT 90.5 /
# 90.7%; PPO +0.705 / +0.674 with 89.0 / 90.1%; DPO +0.515 / +0.496 with 89.4 / 90.0%.
# Since 2026-12-25 (2-core AMD EPYC, idle): DPO in batches of 128 for 32 steps at lr 6e-4, sft_weight 3 (see the
# dpo section), and fewer held-out evaluations in sft, reward and dpo (bit-identical models). A fresh clone of
# 48459ab (06:03 UTC): make demo 5:27 with installation, pipeline 4:02 (task 3, base 102, sft 45, prefs 7, reward
# 20, ppo 36, dpo 12, eval 11 s); SFT, PPO and the reward model as below; DPO +0.582 gold at KL 0.78 with 89.5%
# grammatical (200 x 8 samples at seeds 1 / 2: +0.525 / +0.495 with 91.6% / 90.0%). In one sitting (06:09-06:17
# UTC, a checkout of each): 22a6de7 258 s, this file 253 s. The same machine at 05:11 UTC, 22a6de7: 5:06 (base
# 118, sft 70, reward 33, ppo 46 s): its speed moves by a quarter from hour to hour.
# DPO from 2026-12-22 14:40 UTC: one pair per prompt (pair_selection best_vs_worst) with an RPO term (sft_weight 2):
# +0.503 gold at KL 0.51 with 91% grammatical on the SFT model below (was +0.351 at 0.44 with 89%; see the dpo section).
# A fresh clone of de6b4a7 (15:05 UTC, idle): make demo 4:14 after installation, pipeline 4:07 (task 3, base 98,
# sft 54, prefs 9, reward 24, ppo 35, dpo 9, eval 10 s); SFT, PPO and the reward model as below.
# This file, 2026-12-22 12:30-12:45 UTC, the AMD EPYC below, idle, checkout: 48k SFT demonstrations (the task's
# default is 4k) and 1500 SFT steps, one pass, so SFT no longer memorises its 4k examples over 8 epochs (its
# held-out loss rose from 1.357 to 1.389 during SFT; now it falls to 1.311), and PPO kl_coef 0.2 for 40 steps.
# A fresh clone of e8b16e2 (13:01 UTC): make demo 3:53 after installation, pipeline 3:47 (task 3, base 85, sft 53,
# prefs 7, reward 23, ppo 35, dpo 9, eval 8 s), the same figures as the checkout.
# At T=1 (report.md, 200 x 2 samples): SFT 92% grammatical (was 89%); PPO +0.780 gold at KL 1.44 with 92%
# (old PPO settings on this SFT model: +0.700 at 1.41 with 88%); DPO +0.351 at KL 0.44 with 89%; reward model
# 0.838 / 0.894 (was 0.800 / 0.893), Pearson 0.933. With 200 x 8 samples at seeds 1-3: SFT 0.90 / 0.91 / 0.91,
# PPO 0.89 / 0.90 / 0.89 at +0.70-0.72, DPO 0.91 / 0.92 / 0.92 at +0.29-0.34. Tried and not kept: a 96k-document
# pretraining corpus (SFT 0.89 / 0.89 at 1600 samples, same as 20k); 32k demonstrations and 1000 steps (0.89 /
# 0.89); PPO kl_coef 0.1 x 35 steps (+0.726 at KL 1.65, 87%), 0.3 x 40 (+0.749 at 1.38, 92%), 0.2 x 50 (+0.810
# at 1.64, 89%); DPO 128 steps (+0.545 at KL 1.38 with 78% at step 64), cDPO label smoothing 0.1 x 128 steps
# (+0.569 at 1.30 with 78% at step 64), lr 1e-4 x 192 steps (+0.344 at 0.34 with 91%).
# This file on the AMD EPYC below with the faster sampler of commit 1225078 (2026-12-22 11:51 UTC, idle, checkout):
# pipeline 3:41 (base 98, sft 35, prefs 8, reward 25, ppo 30, dpo 11, eval 10 s); SFT 89% grammatical; PPO +0.649 at
# KL 1.63 with 83%; DPO +0.345 at KL 0.66 with 88%; reward model 0.800 / 0.893, Pearson 0.927 (its rounding changes
# a few draws, so the pairs and what follows them differ from the figures below).
# This file on a 2-core AMD EPYC without AVX-512/AMX (2026-12-22, fresh clone of e7a40c1, idle, 2 threads, the
# Makefile's new default): pipeline 4:36 (base 129, sft 39, prefs 11, reward 28, ppo 37, dpo 15, eval 10 s; 5:09
# with 1 thread). Other floats, other figures: SFT 89% grammatical; PPO +0.621 at KL 1.47 with 85%; DPO +0.378 at
# KL 0.59 with 87%; reward model 0.793 / 0.893, Pearson 0.907. Tried there and not kept: sft 1500 steps (SFT 84%,
# PPO +0.562 at KL 1.32 with 83%, DPO +0.374 at 0.88 with 80%, RM 0.809 / 0.907, Pearson 0.907); reward model 2
# epochs 0.810 / 0.893 (Pearson 0.894), lr 2e-3 0.799 (0.925): train accuracy 0.80-0.83 on the noisy labels, so
# it underfits rather than overfits; on held-out pairs that differ in grammaticality it reaches 0.665 against a
# ceiling of 0.936 (0.832 / 0.880 where both are grammatical).
# This file, a fresh clone on an idle machine, 1 thread (2026-12-15 16:41 UTC, commit 522ec86; make demo 221 s
# with installation, pipeline 2:49): SFT 1000 steps (was 500) and DPO lr 3e-4 (was 4e-4). Pipeline CPU s base
# 67, sft 26, prefs 6, reward 23, ppo 29, dpo 8, eval 7 (167 in all). At T=1: SFT 90% grammatical (was 88%); PPO +0.697 gold over SFT at KL 1.72
# with 86% (was +0.678 at 1.95, 85%); DPO +0.459 at KL 0.74 with 88% (was +0.432 at 1.34, 87%); reward model
# held-out accuracy 0.821 against a Bayes ceiling of 0.894, Pearson with gold 0.955 (was 0.831 / 0.902, 0.953).
# DPO on the same SFT model, tried (16:35 UTC, idle, --resume from the base model): lr 4e-4 +0.497 at KL 1.11 with 83% (flagged as trading fluency); 48 steps
# +0.397 at 0.70, 87%; beta 0.35 +0.433 at 0.93, 89%.
# Annotators' fluency_weight, tried on this file's SFT model (17:00-17:08 UTC, idle): 1.5: RM 0.789 / 0.898, Pearson
# 0.941, PPO +0.670 at KL 1.51 with 88%, DPO +0.382 at 0.54 with 90%; 2.0: RM 0.780 / 0.906, Pearson 0.935, PPO
# +0.678 at KL 1.60 with 89%, DPO +0.389 at 0.57 with 91%. Fluency rises, but the reward model falls further
# from its ceiling and below 0.95 Pearson, so 1.0 stays.
# The file before, a fresh clone on an idle machine (15:30, commit 6587432): make demo 219 s with installation,
# pipeline 2:44 (CPU s base 72, sft 13, prefs 6, reward 23, ppo 30, dpo 8, eval 7). PPO 25 steps: +0.585 at KL
# 1.25, 87%; 40 steps: +0.734 at KL 2.52, 83%; DPO 96 steps: +0.490 at KL 2.55, 75%; 128 steps: +0.587 at KL
# 3.00, 73%: not kept.
# Tried and not kept (15:38, idle, same clone): pretrain 4500 steps: SFT 91% grammatical, RM 0.842 / 0.902 but
# Pearson 0.945, PPO +0.608 at KL 1.82 with 78%, DPO +0.510 at KL 2.25 with 70% (200 CPU s): the aligned models
# lose more fluency than SFT gains.
# Before (hdemo, 14:35, runs/hdemo/final5, ppo 25 steps): the same figures; the 4-layer file rerun at 14:31
# (runs/hdemo/old_idle): pipeline 3:27, 203 CPU s, SFT 72%, PPO +0.637 at KL 1.58 with 79%, DPO +0.603 at KL 2.62
# with 70%. With 2500 pretraining steps, PPO 20 steps, DPO lr 3e-4 (runs/hdemo/final3, load 2.5-4): SFT 84%, PPO
# +0.652 at KL 1.37 with 81%, DPO +0.580 at KL 2.43 with 62%, RM 0.818 / 0.896, 0.934.
# What paid: (1) pretrain.num_layers 2 (was 4): at the same 1500 + 300 steps SFT is 78% grammatical (2 sampling
# seeds, vs 72%) and each step costs ~0.6x, in every stage; 2000 + 500 steps 81%, 2500 + 500 84%, 3000 + 500 88%.
# (2) The held-out evaluations: reward eval_every 25 -> 100 and dpo 10 -> 32 (7 of the reward stage's 9 passes over
# the 1,200 held-out pairs were ~10 of its 35 CPU s; DPO's took over half of its wall time). (3) 2000 preference
# prompts (was 1000, 12k pairs): the 2-layer reward model overfit 6k pairs (train 0.93, held-out 0.807). PPO lr 7e-5
# (at 2500 steps, 30 PPO steps: +0.747 at KL 2.15 but 76% grammatical); DPO beta 0.25 (beta 0.1 at lr 3e-4 or 5e-4:
# KL 5-6 and 48% grammatical). Tried and not kept, on the 4-layer chain (SFT 72%): SFT 600 steps or batch 64 (0.80
# either, 2x the SFT cost), batch 128 at lr 2e-3 (0.83, 4x), pretrain 1000 + SFT 800 (0.81); reward model lr 3e-4 /
# 5e-4 / 3e-3, 2 epochs, weight decay 0.1: held-out expected accuracy 0.789-0.808 (1 epoch at 1e-3: 0.797), so it
# was not short of steps. What stands in the way there: on held-out pairs whose responses differ in grammaticality
# this file's reward model reaches 0.74 against a ceiling of 0.95 (0.86 vs 0.89 where both are grammatical): it
# detects ungrammatical (mostly polarity-incoherent) text poorly. Gold Pearson is no measure of that: a model that
# scored exactly the annotators' utility u = gold + [grammatical] would reach only 0.85 with gold on these samples
# (0.83 on the 4-layer SFT's); this one reaches 0.953 because it follows gold more than grammaticality (Pearson with
# u 0.87; with gold on the grammatical samples 0.97).
# The 4-layer file before (idle, fresh clone, commit d6fddcb): install 80 s, pipeline 4 min 39 s, CPU s base
# 98, sft 21, prefs 9, reward 46, ppo 55, dpo 29, eval 15 (273 in all); SFT 72% grammatical at T=1; PPO +0.587
# gold at KL 1.41, 85% grammatical; DPO +0.603 at KL 2.62, 70%; reward model 0.805 vs Bayes 0.907, Pearson with
# gold 0.876. The figures below are the steps that led there (measured under load).
# Measured on 2026-12-15 with the 4-layer file (a fresh run, then --resume after ppo.max_steps 30 -> 20; machine under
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
  # 48k demonstrations, so that SFT sees each once: with the task's default 4k, 1000 steps were 8 epochs and the
  # held-out SFT loss rose (1.357 -> 1.389); 48k and 1500 steps: 0.90 / 0.91 grammatical at T=1 (2 seeds x 1600
  # samples) against 0.87 / 0.88, held-out loss 1.311 (see the header)
  n_sft_train: 48000
pretrain:
  num_layers: 2  # was 4 (see the header): more fluent at T=1 for the same steps, ~0.6x the cost of a step
  max_length: 64
  batch_size: 32
  max_steps: 3000
  lr: 2.0e-3
  weight_decay: 0.01
  warmup_ratio: 0.03
  eval_every: 250
  log_every: 25
  max_eval_examples: 500
sft:
  max_length: 64
  batch_size: 32
  max_steps: 1500  # one pass over the 48k demonstrations (500: 88% grammatical at T=1; 1000: 90% on 4k, 8 epochs)
  lr: 1.0e-3
  weight_decay: 0.01
  warmup_ratio: 0.05
  eval_every: 250  # was 50: 31 held-out passes were ~8 of the stage's 70 s; the model is the same bit for bit
  log_every: 10
preferences:
  max_train_prompts: 2000
  max_test_prompts: 200
  max_gold_eval_prompts: 200
  # 8 completions a prompt since 2026-12-25 14:10 UTC (was 4): all 28 pairs of each prompt's 8 (56k labelled pairs
  # for the 2,000 training prompts, 5.6k held out), which the reward model trains on in batches of whole prompts
  # (reward.group_responses: each response run once a batch), and DPO's best-vs-worst of 8 (see the header)
  completions_per_prompt: 8
  pairing: all  # all pairs of the completions: K(K-1)/2 comparisons for the sampling cost of K
  # annotators who, like people, prefer fluent text: u = gold + 1.0 * [grammatical] (see the header)
  annotator_utility: rlhf.tasks.sentiment:annotator_utility
  fluency_weight: 1.0
  # the training pairs' completions at temperature 1.15 (held-out pairs and gold-eval samples at 1): more of the
  # SFT model's ungrammatical completions, the ones PPO drifts to, get ranked by the fluency-preferring
  # annotators (see the header)
  train_temperature: 1.15
  max_new_tokens: 32
reward:
  max_length: 96
  center_coef: 0.01
  # batches of 128 pairs: 5 prompts' 28 pairs each, from their 40 responses (group_responses, the default), 431
  # steps over the 56k pairs. On the 4-completion pairs (12k), grouped batches of 32 gave RM 0.825 / 0.891,
  # Pearson 0.926 and PPO 89.0% grammatical, against 0.833, 0.939 and 90.75% for the pairs one by one (see the
  # header for the 8-completion figures).
  batch_size: 128
  num_epochs: 1
  lr: 1.0e-3
  warmup_ratio: 0.05
  eval_every: 500  # start and end only: each pass over the 5.6k held-out pairs costs ~2 s; the model is the same
  log_every: 5
ppo:
  # kl_coef 0.25, tried 2026-12-25 and not kept. 1-thread trials on this file's SFT and reward model, 200 prompts
  # x 8 samples at T=1, sampling seeds 1 / 2 (seed 0 x 2, the demo's own evaluation, in brackets): 0.25 +0.701 /
  # +0.670 gold at KL 1.31 / 1.32 with 91.1% / 92.2% grammatical (+0.747 at 1.37, 91.5%); 0.2 +0.722 / +0.702 at
  # 1.50 / 1.51 with 88.9% / 89.5% (+0.780 at 1.44, 91.75%); 0.3 +0.682 / +0.663, 90.0% / 90.2%; 0.4 +0.675 /
  # +0.651, 91.5% / 91.5% (+0.687 at 1.02, 89.5%). But make demo's own 0.25 run (2 threads, other floats, another
  # model) gave +0.714 / +0.678 with 90.8% / 90.1% (+0.746 at 1.37 with 87.75%; 4 samples a prompt: 89.0%). Over
  # those 3,600 samples 0.25 is 90.2% grammatical and 0.2 89.5%, within one standard error (0.7 points) of each
  # other, and 0.2 has 0.03 more gold; so 0.2 stays.
  # kl_coef 0.2 for 40 steps on the 48k-demonstration SFT model (a 1-thread trial, 200 x 2 samples at T=1): +0.780
  # gold at KL 1.44 with 92% grammatical; the default 0.05 for 30 steps: +0.700 at KL 1.41 with 88%; 0.1 for 35:
  # +0.726 at 1.65 with 87%
  max_steps: 40
  kl_coef: 0.2
  batch_size: 64
  lr: 7.0e-5
  max_new_tokens: 24
  num_eval_prompts: 100
  eval_every: 10
  save_every: 5
  gold_judge: rlhf.tasks.sentiment:gold_judge
  grammar_check: rlhf.tasks.sentiment:grammatical_fraction
dpo:
  max_length: 96
  beta: 0.25  # was 0.1: on the 2-layer chain 0.1 ran to KL 5-6 at 48% grammatical
  # One pair per prompt, its 4 completions' Borda winner over their loser (of the 6 labelled pairs), with an RPO
  # term. Since 2026-12-25: batches of 128 for 32 steps (2 passes over the 2,000 pairs), lr 6e-4, sft_weight 3
  # (was 32 x 64 steps, one pass, lr 3e-4, sft_weight 2). On this file's SFT model, 200 prompts x 8 samples at
  # T=1, sampling seeds 1 / 2: +0.525 / +0.495 gold at KL 0.81 / 0.82 with 91.6% / 90.0% grammatical, against
  # +0.445 / +0.408 at 0.57 with 90.5% / 90.9% before (seed 0 x 2 samples, the demo's own evaluation: +0.582 at
  # 0.78 with 89.5%, before +0.503 at 0.51 with 90.75%). Tried the same way (seeds 1 / 2): 64 x 64 steps at lr
  # 4e-4 +0.574 / +0.532 with 88.6% / 88.4%, and with sft_weight 3 +0.522 / +0.488 with 90.7% / 90.1%; 128 x 32
  # at lr 4e-4 +0.448 / +0.425 with 91.6% / 92.6%; beta 0.5, hinge, more steps at batch 32: more gold, below
  # 90% grammatical. The larger batch, not the second pass, keeps the fluency (32 x 96 steps: 86.8% at seed 0).
  # Also on that line (seeds 1 / 2): 256 x 16 at lr 1e-3 +0.524 / +0.507 with 89.6% / 91.7%; 128 x 32 at 8e-4,
  # sft_weight 4 +0.556 / +0.525 with 90.4% / 90.8%; 128 x 48 +0.563 / +0.544 with 89.6% / 88.9%; and pairs from
  # 8 completions a prompt (preferences.completions_per_prompt 8, 56k labelled pairs): 128 x 32 at 6e-4 +0.646 /
  # +0.615 with 89.1% / 90.1%, at 4e-4 +0.545 / +0.522 with 89.9% / 91.2%.
  pair_selection: best_vs_worst
  sft_weight: 3.0
  batch_size: 128
  max_steps: 32
  lr: 6.0e-4
  warmup_ratio: 0.1
  eval_every: 32  # held-out-pair evaluations at the start and the end only (more of them give the same model)
  max_eval_pairs: 1200  # of the 5.6k held-out pairs, as many as before the 8 completions a prompt
  save_every: 8
  log_every: 4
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
