# Preference pairs for the DPO run from the fluent SFT model (sft_long.yaml): preferences.yaml's settings and prompts
# (the 4000 SFT train prompts of runs/sentiment/task), with the completions sampled from runs/sentiment/sft_long.
#   rlhf preferences --config configs/sentiment/preferences_long.yaml
output_dir: runs/sentiment/preferences_long
seed: 0
model: runs/sentiment/sft_long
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
