# ppo on the sentiment task: the SFT policy (runs/sentiment/sft) against the trained reward model
# (runs/sentiment/reward); gold score (VADER), KL to the SFT model and grammaticality on held-out prompts.
# `rlhf ppo` is `rlhf ppo --algo ppo`:  .venv/bin/python -m cli.main ppo --config configs/sentiment/ppo.yaml
output_dir: runs/sentiment/ppo
model: runs/sentiment/sft
reward_model: runs/sentiment/reward
train_prompts: runs/sentiment/task/rl_prompts_train.jsonl
test_prompts: runs/sentiment/task/rl_prompts_test.jsonl
gold_judge: rlhf.tasks.sentiment:gold_judge
grammar_check: rlhf.tasks.sentiment:grammatical_fraction
algo: ppo
max_steps: 60
batch_size: 64
eval_every: 10
save_every: 10
