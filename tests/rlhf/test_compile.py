"""``--compile true``: the stage trains through torch.compile (accelerate's inductor backend) and gives the
eager run's losses and weights to float tolerance (inductor's fused kernels reassociate float sums), saved
under the model's own parameter names (no ``_orig_mod.`` prefix)."""

from __future__ import annotations

import json

import pytest

from cli.main import main
from tests.rlhf.tiny_models import build_all, datasets_for


def test_compiled_sft_equals_eager(tmp_path):
    import torch
    from safetensors.torch import load_file

    model = build_all(tmp_path / "models", ["llama"])["llama"].path
    data = datasets_for(tmp_path / "data")
    from torch._dynamo.utils import counters

    counters.clear()
    losses, weights = {}, {}
    for flag in ("false", "true"):
        out = tmp_path / f"sft_{flag}"
        assert main(["sft", "--model", str(model), "--output_dir", str(out), "--train_data",
                     str(data["sft_messages"]), "--eval_data", "null", "--max_length", "48", "--batch_size", "4",
                     "--max_steps", "3", "--log_every", "1", "--threads", "2", "--tensorboard", "false",
                     "--compile", flag]) == 0
        rows = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
        losses[flag] = [r["train/loss"] for r in rows if "train/loss" in r]
        weights[flag] = load_file(str(out / "model.safetensors"))
    assert counters["stats"]["unique_graphs"] > 0  # dynamo compiled graphs (only the compiled run can have)
    assert len(losses["true"]) == 3
    assert losses["true"] == pytest.approx(losses["false"], rel=1e-4)
    assert sorted(weights["true"]) == sorted(weights["false"])
    for k, w in weights["false"].items():
        torch.testing.assert_close(weights["true"][k], w, rtol=1e-4, atol=1e-5)
    # the run trained: the weights moved from the start
    start = load_file(str(model / "model.safetensors"))
    assert any(not torch.equal(start[k], weights["true"][k]) for k in start if k in weights["true"])
