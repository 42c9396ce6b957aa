"""Two nodes, simulated on one machine: two `accelerate launch` node groups (``--num_machines 2``, machine ranks
0 and 1, one process each, the main address on the loopback) train one SFT run together, and it ends with the
weights of one process with twice the batch (to 1e-5), one set of outputs written by the global main process.

This is the launch of docs/distributed.md's cluster recipe (one `accelerate launch` per node, the same
``--main_process_ip``/``--main_process_port`` on each): only the address differs on a real cluster.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from cli.main import main
from rl_core.infra.runs import read_metrics
from tests.distributed.test_launch import REPO, _free_port, _max_diff


def _node_config(path: Path, rank: int, port: int) -> Path:
    """configs/accelerate/two_nodes.yaml for node ``rank`` of 2 on the loopback (1 process per node)."""
    cfg = yaml.safe_load((REPO / "configs" / "accelerate" / "two_nodes.yaml").read_text())
    cfg.update(machine_rank=rank, main_process_ip="127.0.0.1", main_process_port=port, num_processes=2)
    path.write_text(yaml.safe_dump(cfg))
    return path


def test_two_node_groups_train_the_run_of_one_process(tmp_path, tiny_model_dir, sft_files):
    out = tmp_path / "two_nodes"
    args = ["sft", "--model", str(tiny_model_dir), "--train_data", str(sft_files["train"]), "--eval_data", "null",
            "--max_steps", "3", "--save_every", "2", "--log_every", "1", "--max_length", "48", "--lr", "0.002",
            "--group_by_length", "false", "--tensorboard", "false"]
    port = _free_port()
    # one thread per process: each node would otherwise take every core (it has one local process)
    env = {**os.environ, "RLHF_THREADS": "1"}
    nodes = [subprocess.Popen([sys.executable, "-m", "accelerate.commands.launch", "--config_file",
                               str(_node_config(tmp_path / f"node{r}.yaml", r, port)), "-m", "cli.main", *args,
                               "--batch_size", "4", "--output_dir", str(out)],
                              cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for r in (0, 1)]
    try:
        logs = [n.communicate(timeout=400) for n in nodes]
    finally:
        for n in nodes:
            if n.poll() is None:
                n.kill()
    for r, (n, (_, err)) in enumerate(zip(nodes, logs)):
        assert n.returncode == 0, f"node {r}:\n{err[-3000:]}"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["num_processes"] == 2 and summary["steps"] == 3
    # the global main process (node 0) prints and writes; node 1 runs the same steps silently
    assert "# rlhf sft: resolved config" in logs[0][1] and "# rlhf sft: resolved config" not in logs[1][1]
    state = json.loads((out / "checkpoints" / "step-0000003" / "trainer_state.json").read_text())
    assert state["num_processes"] == 2
    assert {p.name for p in (out / "checkpoints" / "step-0000003").glob("random_states_*.pkl")} == {
        "random_states_0.pkl", "random_states_1.pkl"}

    one = tmp_path / "one"
    assert main([*args, "--batch_size", "8", "--output_dir", str(one), "--threads", "1"]) == 0
    assert _max_diff(tiny_model_dir, out) > 1e-4, "training did not move the weights"
    assert _max_diff(one, out) < 1e-5
    losses = [[r["train/loss"] for r in read_metrics(d) if "train/loss" in r] for d in (one, out)]
    assert losses[0] == pytest.approx(losses[1], rel=1e-5)
