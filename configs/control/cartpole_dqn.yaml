# DQN on CartPole-v1 (Mnih et al. 2015): Huber loss, a hard target copy before each burst of updates, epsilon
# from 1 to 0.04 over the first 8k env steps (rl-zoo: 16% of its 50k); bursts of 128 gradient steps every 256 env
# steps on a 256 x 256 network (rl-zoo's tuned schedule and network).
# Target: deterministic eval mean >= 475 within 100k env steps. Measured 2026-12-15 (eval every 5000, 1 thread,
# load ~3.5): reached at 25000 / 35000 / 35000 env steps on seeds 1 / 2 / 3 (40 / 74 / 85 s of training); with a
# 64 x 64 network 30000 / 55000 / 80000. SB3's DQN on rl-zoo's settings, same protocol: seed 1 at 10240 (27.9 s).
# Semantics checked line by line against SB3 2.9.2's DQN (target copied every 10 env steps during collection =
# a copy before each burst, as our copy after every 128 gradient steps; epsilon over 8k env steps; first burst
# after learning_starts; smooth L1; clip 10; bootstrap on truncation only; default nn.Linear init): the one
# difference was Adam's eps (SB3's DQNPolicy passes none: torch's 1e-8), now set below. After it, with
# benchmarks/control_vs_sb3.py --algos dqn --seeds 1 2 3 (2026-12-15 11:35-11:46 UTC, load 3.5 -> 2.7, under
# load): ours 30000 / 25000 / 40000 env steps (184.5 / 119.2 / 97.1 s), SB3 10240 / 35072 / 30208
# (44.0 / 116.9 / 75.7 s): medians 30000 vs 30208 env steps (0.99), 119.2 vs 75.7 s (1.57, noisy load).
# Then `vectorization: sync` (the native env's NEXT_STEP reset-only steps took vector steps, so train_freq's
# bursts came later in env steps than SB3's): same benchmark, 11:51-11:55 UTC, load 2.5 -> 2.2, under load:
# ours 30000 / 20000 / 10000 env steps (59.1 / 28.8 / 14.7 s), SB3 10240 / 35072 / 30208 (16.6 / 71.3 / 53.6 s):
# medians 0.66x env steps, 0.54x wall clock (benchmarks/results/control_vs_sb3_dqn_sync.json).
# Idle, all six algorithms (12:24-12:42 UTC): 0.66x env steps, 0.64x wall clock, both sides ~1.5 ms per env step.
# Then training flushes subnormal floats to zero (rl_core.control.run.flush_denormals): Adam's moments of dead ReLU
# units decay into the subnormal range (27% of the state after 10k env steps), where the fused Adam step took 7x
# longer on average (0.75 vs 0.11 ms); results are bit-identical. benchmarks/control_vs_sb3.py --algos dqn trpo --seeds 1 2 3 --out
# runs/h19/cv.json (13:54-14:01 UTC, load 5.8 -> 6.0, peaks of 8, under load): ours 30000 / 20000 / 10000 env
# steps (64.9 / 34.5 / 19.2 s), SB3 10240 / 35072 / 30208 (23.7 / 122.6 / 97.1 s): 0.66x env steps, 0.36x wall clock.
env_id: CartPole-v1
algo: dqn
total_env_steps: 100000
num_envs: 1
vectorization: sync  # SAME_STEP: every step a transition, so train_freq and epsilon count env steps as in SB3
hidden_sizes: [256, 256]
activation: relu
lr: 0.0023
gamma: 0.99
minibatch_size: 64
buffer_size: 100000
learning_starts: 1000
train_freq: 256
gradient_steps: 128
tau: 1.0
target_update_interval: 128
exploration_initial_eps: 1.0
exploration_final_eps: 0.04
exploration_fraction: 0.08
max_grad_norm: 10.0
adam_eps: 1.0e-8  # SB3's DQNPolicy passes no eps to Adam (torch's 1e-8); our default 1e-5 is SB3's on-policy one
eval_every: 5000
eval_episodes: 10
solve_threshold: 475
checkpoint_every: 50000
log_every: 1000
