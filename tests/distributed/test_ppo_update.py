"""Distributed RLHF: on the same rollouts, one PPO / RLOO / GRPO update on 2 processes -- DDP, or FSDP2 with the
policy (and value head) sharded -- gives the weights one process gives on the whole batch, to 1e-5.

What makes it exact (docs/distributed.md): each process runs the stage's phases on its own rows; the token-level
losses are normalised by the token count of the whole minibatch over every process (``ppo_update``'s
``reduce_count``), PPO's advantages are whitened by the statistics of the whole batch (``masked_whiten``'s
``all_reduce``), RLOO/GRPO group baselines stay on one process (the k samples of a prompt are never split), and
the gradients are averaged (DDP's all-reduce, FSDP's reduce-scatter). The rollouts are fixed by
tests/distributed/ppo_update_worker.py: every layout samples the whole batch with one generator.
"""

from __future__ import annotations

import sys

import pytest

from tests.distributed import ppo_update_worker as worker
from tests.distributed.test_launch import accelerate_config, run_launch


def _weights(path):
    from safetensors.torch import load_file

    return load_file(str(path))


@pytest.fixture(scope="module")
def one_process(tmp_path_factory, tiny_model_dir):
    out = tmp_path_factory.mktemp("one")
    for algo in worker.ALGOS:
        worker.one_update(algo, str(tiny_model_dir), out)
    return out


@pytest.mark.parametrize("config", ["multi_cpu.yaml", "fsdp_cpu.yaml"])
def test_one_update_on_two_processes_equals_one_process(one_process, tmp_path, tiny_model_dir, config):
    cmd = [sys.executable, "-m", "accelerate.commands.launch", "--config_file",
           str(accelerate_config(tmp_path / "acc.yaml", config)), "-m", "tests.distributed.ppo_update_worker",
           "--model", str(tiny_model_dir), "--out", str(tmp_path)]
    proc = run_launch(cmd, timeout=400)  # (its outputs are overwritten by a retry)
    assert proc.returncode == 0, proc.stderr[-4000:]
    start = _weights(tiny_model_dir / "model.safetensors")
    for algo in worker.ALGOS:
        one, two = _weights(one_process / f"{algo}.safetensors"), _weights(tmp_path / f"{algo}.safetensors")
        assert one.keys() == two.keys(), algo
        moved = max(float((one[f"policy.{n}"] - w).abs().max()) for n, w in start.items() if f"policy.{n}" in one)
        assert moved > 1e-4, f"{algo}: the update did not move the policy"
        diff = max(float((one[n] - two[n]).abs().max()) for n in one)
        print(f"{algo} under {config}: max abs difference {diff:.1e}, weights moved {moved:.1e}")  # (pytest -s)
        assert diff < 1e-5, f"{algo} under {config}: max abs difference {diff:.2e} (weights moved {moved:.2e})"
