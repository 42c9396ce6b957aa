# GRPO on the sentiment task: the same SFT policy, reward model, prompts, sampling and evaluation as
# configs/sentiment/ppo.yaml, with k=4 responses per prompt (16 prompts x 4 = 64 responses per step, as PPO's 64)
# and no critic. 2-4 minutes on 2 shared CPUs.
#   .venv/bin/python -m cli.main ppo --config configs/sentiment/grpo.yaml
output_dir: runs/sentiment/grpo
model: runs/sentiment/sft
reward_model: runs/sentiment/reward
train_prompts: runs/sentiment/task/rl_prompts_train.jsonl
test_prompts: runs/sentiment/task/rl_prompts_test.jsonl
num_eval_prompts: 200
gold_judge: rlhf.tasks.sentiment:gold_judge
grammar_check: rlhf.tasks.sentiment:grammatical_fraction
algo: grpo
seed: 0
max_steps: 50
batch_size: 16
num_samples_per_prompt: 4
ppo_epochs: 2
minibatch_size: 32
lr: 3.0e-4
lr_scheduler: linear
max_grad_norm: 1.0
clip_eps: 0.2
kl_coef: 0.15
max_new_tokens: 24
temperature: 0.5
eval_every: 10
save_every: 10
# GRPO: advantages (reward - group mean) / group std, PPO clip loss. The KL to the SFT model goes in the REWARD
# here (grpo_kl: reward: the k1-shaped sequence reward score - kl_coef * sum_t KL_t is group-normalised), not in
# the loss as TRL does (grpo_kl: loss, the default: a token-mean k3 penalty, TRL's beta). Measured on this task
# (50 steps, 200 held-out prompts): in the loss, kl_coef 0.15 drifts to KL 8.3 nats with 86% grammatical,
# 0.25 gives gold +0.67 at 82% grammatical, 0.5 holds gold at +0.49; a token-mean penalty does not charge long
# responses more, and the policy pads them with extra (often sentiment-mixed) clauses. In the reward: gold +0.78
# at KL 3.2 with 94% grammatical.
grpo_kl: reward
grpo_scale_std: true
kl_estimator: k1
