"""LoRA under DDP (``accelerate launch``, 2 CPU processes, gloo), fp32 and ``--precision bf16`` (whose frozen
adapted base weights are kept in bf16: a module of mixed dtypes under DDP). Each run trains and saves one adapter,
and agrees with one process on twice the batch: fp32 to 1e-5; bf16 in the direction of the trained update."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from cli.main import main
from tests.distributed.test_launch import REPO, accelerate_config, run_launch
from tests.rlhf.tiny_models import build_all, datasets_for


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_lora_sft_on_two_processes_equals_one(tmp_path, precision):
    import torch
    from safetensors.torch import load_file

    model = build_all(tmp_path / "models", ["llama"])["llama"].path
    data = datasets_for(tmp_path / "data")
    common = ["sft", "--model", str(model), "--train_data", str(data["sft_messages"]), "--eval_data", "null",
              "--max_length", "48", "--max_steps", "3", "--lr", "1e-2", "--tensorboard", "false",
              "--peft.enabled", "true", "--peft.r", "4", "--peft.alpha", "8", "--precision", precision]
    two = tmp_path / "two"
    cmd = [sys.executable, "-m", "accelerate.commands.launch", "--config_file",
           str(accelerate_config(tmp_path / "acc.yaml")), "-m", "cli.main", *common, "--output_dir", str(two),
           "--batch_size", "2", "--threads", "1"]
    proc = run_launch(cmd, timeout=300)
    assert proc.returncode == 0, proc.stderr[-4000:]
    if precision == "bf16":
        assert "(bfloat16, float32)" in proc.stderr  # the parameter report: the frozen base kept in bf16
    assert main([*common, "--output_dir", str(tmp_path / "one"), "--batch_size", "4", "--threads", "1"]) == 0
    a = load_file(str(two / "adapter_model.safetensors"))
    b = load_file(str(tmp_path / "one" / "adapter_model.safetensors"))
    assert a.keys() == b.keys() and a
    start = {k: v for k, v in a.items() if "lora_B" in k}
    assert any(v.abs().max() > 0 for v in start.values()), "the adapter did not train (B starts at 0)"
    if precision == "fp32":
        for k in a:
            torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-5)
        return
    # bf16: the two splits of the batch round differently, and Adam's first steps move every weight by about lr
    # whatever its gradient's size, so a weight whose gradient is near 0 can move either way. What must agree is
    # the update as a whole: the trained B matrices (0 at the start) point the same way
    trained = [k for k in a if "lora_B" in k]
    cos = torch.nn.functional.cosine_similarity(torch.cat([a[k].flatten() for k in trained]),
                                                torch.cat([b[k].flatten() for k in trained]), dim=0)
    assert cos > 0.99, float(cos)  # (measured 0.9987; fp32 above checks the gradient sync exactly)
