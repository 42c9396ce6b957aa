# Synthetic preference pairs for the sentiment task: the SFT policy writes 4 completions per prompt, the gold
# judge (VADER compound, in [-1, 1]) scores them, and a simulated annotator labels each of the 6 pairs per prompt
# with P(a preferred to b) = sigmoid((g(a) - g(b)) / tau), one seeded draw per pair: ~24k train pairs from the
# 4000 SFT train prompts (all 6 pairs per prompt: 3x the comparisons of disjoint pairs for the same samples,
# which lifts the reward model's gold correlation from ~0.95 to ~0.97). Train pairs come from the SFT train prompts,
# test pairs from the SFT test prompts; gold_eval.jsonl holds fresh samples on the RL test prompts (in no pair)
# for the reward model's gold correlation. stats.json records the Bayes-optimal accuracy E[max(p, 1-p)] of the
# test pairs: the ceiling of any reward model.
#   .venv/bin/python -m cli.main preferences --config configs/sentiment/preferences.yaml
output_dir: runs/sentiment/preferences
seed: 0
model: runs/sentiment/sft
train_prompts: runs/sentiment/task/sft_train.jsonl
test_prompts: runs/sentiment/task/sft_test.jsonl
gold_eval_prompts: runs/sentiment/task/rl_prompts_test.jsonl
max_train_prompts: 0
max_test_prompts: 0
max_gold_eval_prompts: 0
gold_eval_samples_per_prompt: 2
completions_per_prompt: 4
pairing: all
judge: rlhf.tasks.sentiment:gold_judge
tau: 0.15
max_new_tokens: 48
temperature: 1.0
top_k: 0
top_p: 1.0
batch_size: 128
