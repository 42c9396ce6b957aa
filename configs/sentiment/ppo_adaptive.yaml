# PPO on the sentiment task as configs/sentiment/ppo.yaml, with the KL coefficient annealed by the adaptive KL
# controller (Ziegler et al. 2019) from 1.0 towards a target of 8 nats, instead of a fixed 0.15.
#   .venv/bin/python -m cli.main ppo --config configs/sentiment/ppo_adaptive.yaml
# Why: with a fixed coefficient PPO reaches the KL-regularised optimum of that coefficient within ~5 steps (KL ~2.4
# at 0.15) and stays there, so a run is one point of the gold-vs-KL frontier, reached by a jump. Starting strong and
# weakening the penalty step by step, the policy moves out along the optimum of each coefficient in turn: one run
# covers the frontier from KL 0 to ~8 nats, and can be stopped (or read, eval every 10 steps) at the KL wanted.
# On the demo's chain (benchmarks/ppo_vs_trl_grpo.py --runs ...,ppo_adaptive, 50 steps, T=0.5, lr 3e-4 constant,
# 2026-12-25), medians of seeds 0-2 / fresh seeds 3-5: gold at KL 1 / 2 / 3 / 5 +0.559 / +0.783 / +0.834 / +0.885
# and +0.551 / +0.779 / +0.850 / +0.882, best gold while >= 90% grammatical +0.906 / +0.908; TRL's GRPOTrainer
# (beta 0.15) +0.498 / +0.687 / +0.816 / +0.876, +0.883 and +0.452 / +0.649 / +0.783 / +0.877, +0.888; this
# ppo.yaml at a fixed 0.15 stays near KL 2.4 (+0.404 / +0.706 / - / -, +0.838 on seeds 0-2).
output_dir: runs/sentiment/ppo_adaptive
model: runs/sentiment/sft
reward_model: runs/sentiment/reward
critic: reward_model
train_prompts: runs/sentiment/task/rl_prompts_train.jsonl
test_prompts: runs/sentiment/task/rl_prompts_test.jsonl
num_eval_prompts: 200
gold_judge: rlhf.tasks.sentiment:gold_judge
grammar_check: rlhf.tasks.sentiment:grammatical_fraction
algo: ppo
seed: 0
max_steps: 50
batch_size: 64
ppo_epochs: 2
minibatch_size: 32
lr: 3.0e-4
lr_scheduler: linear
max_grad_norm: 1.0
clip_eps: 0.2
value_clip_eps: 0.2
vf_coef: 0.1
gamma: 1.0
lam: 0.95
# the KL controller of Ziegler et al. 2019: kl_coef *= 1 + clip(KL / kl_target - 1, -0.2, 0.2) * 64 / kl_horizon
# each step of 64 responses, so from 1.0 it falls by ~10% a step while the KL is below 0.8 x 8 nats
kl_coef: 1.0
adaptive_kl: true
kl_target: 8.0
kl_horizon: 130
kl_estimator: k1
max_new_tokens: 24
temperature: 0.5
eval_every: 10
save_every: 10
