# configs/sentiment/ppo.yaml on the fluent chain (sft_long.yaml -> preferences_long.yaml -> reward_long.yaml): only the
# models, pairs and output directory differ.
#   rlhf ppo --config configs/sentiment/ppo_long.yaml
output_dir: runs/sentiment/ppo_long
model: runs/sentiment/sft_long
reward_model: runs/sentiment/reward_long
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
