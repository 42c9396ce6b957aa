# RLOO on the sentiment task: the same SFT policy, reward model, prompts, sampling and evaluation as
# configs/sentiment/ppo.yaml, with k=4 responses per prompt (16 prompts x 4 = 64 responses per step, as PPO's 64)
# and no critic. 2-4 minutes on 2 shared CPUs.
#   .venv/bin/python -m cli.main ppo --config configs/sentiment/rloo.yaml
output_dir: runs/sentiment/rloo
model: runs/sentiment/sft
reward_model: runs/sentiment/reward
train_prompts: runs/sentiment/task/rl_prompts_train.jsonl
test_prompts: runs/sentiment/task/rl_prompts_test.jsonl
num_eval_prompts: 200
gold_judge: rlhf.tasks.sentiment:gold_judge
grammar_check: rlhf.tasks.sentiment:grammatical_fraction
algo: rloo
seed: 0
max_steps: 50
batch_size: 16
num_samples_per_prompt: 4
ppo_epochs: 1
minibatch_size: 64
lr: 3.0e-4
lr_scheduler: linear
max_grad_norm: 1.0
clip_eps: 0.2
kl_coef: 0.02
max_new_tokens: 24
temperature: 0.5
eval_every: 10
save_every: 10
# RLOO: sequence reward = score - kl_coef * sum_t KL_t (k1), leave-one-out baseline over the k samples.
# One gradient step per batch of 64 responses (ppo_epochs 1, one minibatch) and kl_coef 0.02 (were 2 epochs of
# minibatches of 32 and 0.15): on the demo's chain (benchmarks/ppo_vs_trl_grpo.py, 50 steps, T=0.5, median of
# seeds 0-2, 2026-12-15) gold at KL 1 / 2 / 3 / 5 +0.411 / +0.633 / +0.764 / +0.853 and best gold while >= 90%
# grammatical +0.885, against +0.281 / +0.584 / +0.757 / (KL 5 not reached) / +0.837 before; on fresh seeds 3-5
# +0.405 / +0.630 / +0.709 / +0.830 / +0.867, level with TRL's GRPOTrainer on the same seeds (+0.411 / +0.607 /
# +0.757 / +0.826 / +0.865).
kl_estimator: k1
