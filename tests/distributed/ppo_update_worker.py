"""One PPO / RLOO / GRPO update on fixed rollouts, on however many processes run it (tests/distributed/
test_ppo_update.py): ``accelerate launch [--config_file multi_cpu.yaml | fsdp_cpu.yaml] -m
tests.distributed.ppo_update_worker --model DIR --out DIR``, or :func:`one_update` in a single process.

Every process samples the WHOLE rollout batch with one fixed generator (so the rollouts are the same in every
layout), keeps its contiguous share of the rows (whole prompts: the k samples of a prompt stay together), and
runs the stage's own phases 2-6 on it (:mod:`rlhf.commands.ppo`: score, reference log-probs and values,
KL-shaped rewards, advantages, ``ppo_epochs`` passes of one minibatch each). The main process writes the
resulting weights to ``OUT/<algo>.safetensors``.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import random
from pathlib import Path

import torch

from rl_core.infra.guard import NonFiniteGuard, guarded_clip_grad_norm
from rlhf.commands.ppo import PPOConfig, advantages_for, generate, load_models, reference_logprobs, score, \
    shaped_rewards, update
from rlhf.engine import end_processes, start_run
from rlhf.scorers import load_scorers
from rlhf.tasks.sentiment import sample_review

ALGOS = ("ppo", "rloo", "grpo")
PROMPTS = 8  # in the whole batch
NEW_TOKENS = 6


def prompts() -> list[str]:
    """The openings of a few of the sentiment task's reviews (its grammar, seed 0)."""
    rng = random.Random(0)
    return [sample_review(rng)[0] for _ in range(PROMPTS)]


def one_update(algo: str, model: str, out: Path) -> None:
    """One update of ``algo`` (see the module docstring); the main process writes ``out/<algo>.safetensors``."""
    k = 1 if algo == "ppo" else 2
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rows = PROMPTS * k // world  # this process's rows: one minibatch
    # the whole batch's PROMPTS x k rows are one minibatch split over the processes; two passes over it
    cfg = PPOConfig(output_dir=str(out / f"run-{algo}"), model=model, reward_model="rlhf.tasks.sentiment:gold_judge",
                    critic="value_head", algo=algo, num_samples_per_prompt=k, batch_size=PROMPTS // world,
                    minibatch_size=rows, ppo_epochs=2, lr=1e-3, max_steps=1, max_new_tokens=NEW_TOKENS,
                    test_prompts=None, tensorboard=False, lr_scheduler="constant", kl_coef=0.1)
    run = start_run(cfg, stage=algo)
    device = run.accelerator.device
    tokenizer, policy_and_critic, ref = load_models(cfg, device)
    scorers = load_scorers([cfg.reward_model], device=device, batch_size=cfg.reward_batch_size, what=["reward_model"])
    everything = [p for p in prompts() for _ in range(k)]
    model, optimizer, _, _, _ = run.setup_training(policy_and_critic, run.dataloader(prompts(), list))
    trained = run.accelerator.unwrap_model(model)

    # 1. the same rollouts in every layout: the whole batch, one generator; then this process's rows
    with run.full_weights(model):
        rollout, responses = generate(trained.policy, tokenizer, everything, cfg, torch.Generator().manual_seed(7),
                                      device)
    mine = slice(run.accelerator.process_index * rows, (run.accelerator.process_index + 1) * rows)
    rollout = dataclasses.replace(rollout, input_ids=rollout.input_ids[mine], attention_mask=rollout.attention_mask[mine],
                                  response_mask=rollout.response_mask[mine], logprobs=rollout.logprobs[mine])
    mine_prompts, responses = everything[mine], responses[mine]
    # 2-6. the stage's phases on this share
    scores, _ = score(scorers, mine_prompts, responses, rollout, tokenizer.eos_token_id, cfg, device)
    ref_logprobs, old_values = reference_logprobs(ref, trained, rollout, cfg.temperature)
    rewards, _ = shaped_rewards(scores, rollout, ref_logprobs, cfg.kl_coef, cfg, run.sum_over_processes)
    batch = {"input_ids": rollout.input_ids, "attention_mask": rollout.attention_mask,
             "old_logprobs": rollout.logprobs, "mask": rollout.token_mask,
             **advantages_for(run, cfg, scores, rewards, ref_logprobs, old_values, rollout.token_mask)}
    guard = NonFiniteGuard(algo, "stop", update="minibatch update", warn=run.print)
    clip = guarded_clip_grad_norm(guard, run.grad_clipper(model), where=lambda: "the update")
    update(model, trained, batch, rollout.prompt_length, optimizer, cfg, cfg.kl_coef, torch.Generator().manual_seed(1),
           run, clip)
    state = run.full_state_dict(model)
    if run.is_main:
        from safetensors.torch import save_file

        state = state if state is not None else trained.state_dict()
        save_file({n: t.detach().cpu().contiguous() for n, t in state.items() if n != "policy.lm_head.weight"},
                  str(out / f"{algo}.safetensors"))
    run.accelerator.wait_for_everyone()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--algos", default=",".join(ALGOS))
    args = ap.parse_args()
    torch.set_num_threads(1)
    for algo in args.algos.split(","):
        one_update(algo, args.model, Path(args.out))
    end_processes()


if __name__ == "__main__":
    main()
