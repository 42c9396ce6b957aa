"""DeepSpeed ZeRO-2 and ZeRO-3 on 2 CPU processes (gloo): an SFT run under configs/accelerate/deepspeed_zero{2,3}.yaml
ends with the weights of one process with twice the batch (to 1e-5), its checkpoint is DeepSpeed's, its final
model one plain Hugging Face directory.

Slow and optional: deepspeed is not a dependency (``pip install -e .[deepspeed]``), and its first run on a
machine JIT-compiles its CPU communication op (minutes). ``pytest -m slow tests/distributed/test_deepspeed.py``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import yaml

from cli.main import main
from tests.distributed.test_launch import REPO, _free_port, _max_diff

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("stage", [2, 3])
def test_zero_sft_equals_one_process_with_twice_the_batch(tmp_path, tiny_model_dir, sft_files, stage):
    pytest.importorskip("deepspeed")
    cfg = yaml.safe_load((REPO / "configs" / "accelerate" / f"deepspeed_zero{stage}.yaml").read_text())
    cfg.update(num_processes=2, main_process_port=_free_port())
    (tmp_path / "ds.yaml").write_text(yaml.safe_dump(cfg))
    args = ["sft", "--model", str(tiny_model_dir), "--train_data", str(sft_files["train"]), "--eval_data", "null",
            "--max_steps", "3", "--save_every", "2", "--log_every", "1", "--max_length", "48", "--lr", "0.002",
            "--group_by_length", "false", "--tensorboard", "false"]
    out = tmp_path / "zero"
    proc = subprocess.run([sys.executable, "-m", "accelerate.commands.launch", "--config_file", str(tmp_path / "ds.yaml"),
                           "-m", "cli.main", *args, "--batch_size", "4", "--output_dir", str(out)],
                          cwd=REPO, capture_output=True, text=True, timeout=1500, env={**os.environ, "RLHF_THREADS": "1"})
    assert proc.returncode == 0, proc.stderr[-4000:]
    state = json.loads((out / "checkpoints" / "step-0000003" / "trainer_state.json").read_text())
    assert state["distributed_type"] == "DistributedType.DEEPSPEED" and state["num_processes"] == 2
    assert (out / "checkpoints" / "step-0000003" / "pytorch_model").is_dir()  # DeepSpeed's partitioned states
    one = tmp_path / "one"
    assert main([*args, "--batch_size", "8", "--output_dir", str(one), "--threads", "1"]) == 0
    assert _max_diff(tiny_model_dir, out) > 1e-4, "training did not move the weights"
    assert _max_diff(one, out) < 1e-5
