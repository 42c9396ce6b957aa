"""The data-parallel pieces that need no second process: exact per-token loss normalisation, the resume
position across process counts, the sharded map, run_on_main and the CLI's --accelerate_config plumbing.
The launched runs are in test_launch.py."""

from __future__ import annotations

import pytest
import torch

from rl_core.infra.config import UserError
from rlhf.engine import TrainConfig, resume_position, run_on_main, start_run


def _token_batches(lengths: list[int], seed: int = 0) -> list[dict[str, torch.Tensor]]:
    """One micro-batch per length: a ``[1, T]`` row of features with T target tokens."""
    g = torch.Generator().manual_seed(seed)
    return [{"x": torch.randn(1, t, 3, generator=g), "y": torch.randn(1, t, generator=g)} for t in lengths]


def _grads(tmp_path, lengths, count: bool) -> torch.Tensor:
    cfg = TrainConfig(output_dir=str(tmp_path), tensorboard=False, max_steps=1)
    run = start_run(cfg, stage="toy")
    torch.manual_seed(0)
    model = torch.nn.Linear(3, 1)

    def loss_fn(b, reduction):
        err = (model(b["x"]).squeeze(-1) - b["y"]) ** 2  # one loss term per token
        return (err.sum() if reduction == "sum" else err.mean()), {}

    if count:
        run.accumulate(model, _token_batches(lengths), lambda b: loss_fn(b, "sum"), count_fn=lambda b: b["y"].numel())
    else:
        run.accumulate(model, _token_batches(lengths), lambda b: loss_fn(b, "mean"))
    return torch.cat([p.grad.flatten() for p in model.parameters()])


def test_count_fn_gives_the_global_token_mean_whatever_the_split(tmp_path):
    # Micro-batches of 2 and 7 tokens: the mean of per-micro-batch means weighs a token of the short one
    # 3.5x more than one of the long one; count_fn normalises by the step's total token count instead.
    # Data parallelism is the same split across processes (DDP averages per-process gradients), so this
    # is what makes a 2-process SFT step equal a 1-process step on the combined batch.
    split = _grads(tmp_path / "a", [2, 7], count=True)
    rows = _token_batches([2, 7])
    one = [{"x": torch.cat([r["x"] for r in rows], 1), "y": torch.cat([r["y"] for r in rows], 1)}]
    # the same 9 tokens as ONE micro-batch with a plain mean loss
    cfg = TrainConfig(output_dir=str(tmp_path / "c"), tensorboard=False, max_steps=1)
    run = start_run(cfg, stage="toy")
    torch.manual_seed(0)
    model = torch.nn.Linear(3, 1)
    run.accumulate(model, one, lambda b: (((model(b["x"]).squeeze(-1) - b["y"]) ** 2).mean(), {}))
    whole = torch.cat([p.grad.flatten() for p in model.parameters()])
    torch.testing.assert_close(split, whole, rtol=1e-6, atol=1e-7)
    naive = _grads(tmp_path / "d", [2, 7], count=False)
    assert (naive - whole).abs().max() > 1e-3  # the mean of means is a different objective


@pytest.mark.parametrize("args, expected", [
    ((0, 4, 10, 2, 2), (0, 4)),    # same process count: unchanged
    ((1, 3, 10, 2, 1), (1, 6)),    # 3 batches on each of 2 processes = the first 6 of the epoch
    ((0, 4, 10, 1, 2), (0, 2)),
    ((2, 5, 5, 2, 4), (3, 0)),     # the checkpoint closed its epoch
])
def test_resume_position_carries_over(args, expected):
    assert resume_position(*args, max_steps=100) == expected


@pytest.mark.parametrize("args, kw, message", [
    ((0, 3, 10, 1, 2), dict(max_steps=100), "do not split evenly over 2 processes"),
    ((0, 4, 10, 1, 2), dict(max_steps=0), "planned in num_epochs"),
    ((0, 4, 10, 1, 2), dict(max_steps=100, saved_type="DistributedType.DEEPSPEED"), "DeepSpeed"),
])
def test_resume_position_refuses_in_one_line(args, kw, message):
    with pytest.raises(UserError, match=message) as e:
        resume_position(*args, **kw)
    assert "\n" not in str(e.value) and "resume with" in str(e.value)


def test_map_sharded_and_helpers_in_one_process(tmp_path):
    run = start_run(TrainConfig(output_dir=str(tmp_path), tensorboard=False), stage="toy")
    assert run.map_sharded(lambda part: [x * 2 for x in part], [1, 2, 3]) == [2, 4, 6]
    assert run.mean_over_processes(1.5) == 1.5
    assert run_on_main(lambda: 7) == 7


def test_cli_accelerate_config_flag(tmp_path, capsys, tiny_model_dir, sft_files):
    from cli.main import DISTRIBUTED, _without_flag, main

    assert _without_flag(["sft", "--accelerate_config", "a.yaml", "--lr", "1"], "--accelerate_config") == ["sft", "--lr", "1"]
    assert _without_flag(["sft", "--accelerate_config=a.yaml"], "--accelerate_config") == ["sft"]
    assert {"sft", "reward", "dpo", "ppo", "pipeline"} <= set(DISTRIBUTED)
    out = tmp_path / "run"
    code = main(["sft", "--model", str(tiny_model_dir), "--train_data", str(sft_files["train"]), "--output_dir",
                 str(out), "--accelerate_config", str(tmp_path / "missing.yaml")])
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert code == 2 and err.startswith("error: --accelerate_config: no such file") and not out.exists()
    # single-process commands do not take it
    assert main(["evaluate", "--accelerate_config", "x.yaml"]) == 2
    assert "unknown option '--accelerate_config'" in capsys.readouterr().err


class _ThreadGroup:
    """An all-reduce (sum) between ``n`` threads: each worker of a simulated data-parallel group calls it in
    the same order, as processes call torch.distributed.all_reduce."""

    def __init__(self, n: int):
        import threading

        self.n, self.barrier, self.slots = n, threading.Barrier(n), [None] * n

    def run(self, fn, shards):
        import threading

        results = [None] * self.n

        def work(i):
            results[i] = fn(shards[i], lambda t: self._reduce(i, t))

        threads = [threading.Thread(target=work, args=(i,)) for i in range(self.n)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        return results

    def _reduce(self, i, t):
        self.slots[i] = t.clone()
        self.barrier.wait()
        total = sum(self.slots)
        self.barrier.wait()  # every worker has read the slots before the next call overwrites them
        return total


@pytest.mark.parametrize("shift_mean", [True, False])
def test_masked_whiten_with_all_reduce_whitens_by_the_whole_batch(shift_mean):
    # PPO's advantage whitening under data parallelism: 2 workers with halves of a batch (different numbers of
    # real tokens) whiten by the statistics of the whole batch, as one worker with all of it does
    from rl_core.masked import masked_whiten

    g = torch.Generator().manual_seed(0)
    x = torch.randn(6, 5, generator=g) * 3 + 1
    mask = (torch.rand(6, 5, generator=g) > 0.3).float()
    mask[0, 0] = mask[3, 0] = 1.0
    whole = masked_whiten(x, mask, shift_mean=shift_mean)
    halves = _ThreadGroup(2).run(lambda s, red: masked_whiten(s[0], s[1], shift_mean=shift_mean, all_reduce=red),
                                 [(x[:2], mask[:2]), (x[2:], mask[2:])])
    torch.testing.assert_close(torch.cat(halves), whole, rtol=1e-6, atol=1e-6)
    # without it each worker whitens by its own shard: a different result
    local = torch.cat([masked_whiten(x[:2], mask[:2], shift_mean=shift_mean), masked_whiten(x[2:], mask[2:],
                                                                                          shift_mean=shift_mean)])
    assert (local - whole).abs().max() > 1e-2
    # one worker: all_reduce is the identity, the plain result
    torch.testing.assert_close(masked_whiten(x, mask, all_reduce=lambda t: t), masked_whiten(x, mask))
