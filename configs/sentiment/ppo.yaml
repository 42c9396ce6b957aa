# RLHF-PPO on the sentiment task: the SFT policy (runs/sentiment/sft) against the trained reward model
# (runs/sentiment/reward), with a critic initialised from that reward model. Held-out evaluation every 10 steps:
# gold score (VADER), KL(policy || SFT) in nats per response, reward, grammatical fraction. 3-7 minutes on 2 shared CPUs.
#   .venv/bin/python -m cli.main ppo --config configs/sentiment/ppo.yaml
# Sampling at temperature 0.5 (training and evaluation alike, so KL compares like with like): the SFT model
# mixes sentiments within a response at temperature 1 (about half of its samples are not grammatical), and the
# reward cannot see that. Measured on the chain these configs build: gold -0.16 -> +0.77 at KL 3.6 in 50 steps,
# but grammatical 0.57 (SFT 0.77 at T=0.5). From the fluent SFT model (ppo_long.yaml): -0.16 -> +0.78 at KL 3.0
# with 0.985 grammatical.
output_dir: runs/sentiment/ppo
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
kl_coef: 0.15
kl_estimator: k1
max_new_tokens: 24
temperature: 0.5
eval_every: 10
save_every: 10
