"""rlhf ppo with several rewards (a reward model plus weighted functions) and GRPO's loss aggregation and reward
scaling flags, on tiny models: the combined score is the core's combine_rewards of each reward's scores, each
reward's mean is logged under its own name, and every flag runs."""

from __future__ import annotations

import json
import math

import pytest
import torch

from rl_core.advantages import combine_rewards
from rl_core.infra.config import ConfigError
from rl_core.infra.runs import read_metrics
from rlhf.commands.ppo import PPOConfig, score, train_ppo
from rlhf.rewards import response_words
from rlhf.rollout import Rollout
from tests.rlhf.test_ppo import build_ppo_world, tiny_ppo_kwargs


@pytest.fixture(scope="module")
def world(tmp_path_factory, tokenizer, tiny_model_dir, sft_files):
    return build_ppo_world(tmp_path_factory.mktemp("ppo_rewards_world"), tokenizer, tiny_model_dir, sft_files)


def _rollout(n):
    ids = torch.ones(n, 3, dtype=torch.long)
    return Rollout(ids, torch.ones_like(ids), torch.ones_like(ids), torch.zeros(n, 2), 1)


@pytest.mark.parametrize("aggregation", ["sum_then_normalize", "normalize_then_sum"])
@pytest.mark.parametrize("algo", ["ppo", "grpo"])
def test_score_combines_every_reward(world, aggregation, algo):
    prompts = ["a", "a", "b", "b"]
    responses = ["one", "one two three", "x y", "x y z w"]
    consts = lambda p, r: [0.5, -1.0, 2.0, 0.0]  # noqa: E731
    cfg = PPOConfig(**tiny_ppo_kwargs(world, algo, "/tmp/unused", extra_rewards=["rlhf.rewards:response_words"],
                                      reward_weights=[1.0, -0.25], reward_aggregation=aggregation,
                                      missing_eos_penalty=None))
    scores, means = score([("rm", consts), ("response_words", response_words)], prompts, responses,
                          _rollout(4), 1, cfg, "cpu")
    per = torch.tensor([consts(prompts, responses), response_words(prompts, responses)]).T
    want = combine_rewards(per, [1.0, -0.25], aggregation, group_size=2 if algo == "grpo" else None)
    torch.testing.assert_close(scores, want)
    assert means == {"rewards/rm/mean": pytest.approx(0.375), "rewards/response_words/mean": pytest.approx(2.5)}


def test_single_reward_is_unchanged(world):
    cfg = PPOConfig(**tiny_ppo_kwargs(world, "ppo", "/tmp/unused", missing_eos_penalty=None))
    scores, means = score([("rm", response_words)], ["a"], ["one two"], _rollout(1), 1, cfg, "cpu")
    assert scores.tolist() == [2.0] and means == {}


def test_ppo_with_a_length_penalty_logs_each_reward(world, tmp_path):
    out = tmp_path / "run"
    train_ppo(PPOConfig(**tiny_ppo_kwargs(world, "ppo", out, extra_rewards=["rlhf.rewards:response_words"],
                                          reward_weights=[1.0, -0.1])))
    rows = [r for r in read_metrics(out) if "objective/scores" in r]
    assert len(rows) == 2
    for r in rows:
        assert "rewards/tiny_reward_model/mean" in r and "rewards/response_words/mean" in r
        assert math.isfinite(r["objective/scores"])


@pytest.mark.parametrize("over", [dict(loss_aggregation="grpo"), dict(loss_aggregation="dr_grpo", scale_rewards="batch"),
                                  dict(loss_aggregation="bnpo", scale_rewards="none", clip_eps_high=0.28,
                                       micro_batch_size=2)])
def test_grpo_flags_run(world, tmp_path, over):
    out = tmp_path / "grpo"
    summary = train_ppo(PPOConfig(**tiny_ppo_kwargs(world, "grpo", out, **over)))
    assert summary["steps"] == 2
    assert all(math.isfinite(r["train/loss"]) for r in read_metrics(out) if "train/loss" in r)


def test_config_checks(world):
    with pytest.raises(ConfigError, match="reward_weights needs one weight per reward"):
        PPOConfig(**tiny_ppo_kwargs(world, "ppo", "/tmp/x", extra_rewards=["rlhf.rewards:response_words"],
                                    reward_weights=[1.0]))
    with pytest.raises(ConfigError, match="loss_aggregation"):
        PPOConfig(**tiny_ppo_kwargs(world, "grpo", "/tmp/x", loss_aggregation="token"))
