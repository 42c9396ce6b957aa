"""FSDP2 on 2 CPU processes (gloo): every LM stage sharded, the same weights as one process, sharded
checkpoints that resume, and final models as plain Hugging Face directories.

1. ``accelerate launch --config_file fsdp_cpu.yaml -m cli.main pipeline`` runs every stage of the tiny pipeline
   with parameters, gradients and optimizer state sharded per decoder block (PPO samples with the policy
   gathered once per rollout; the reward and reference models are replicated). The SFT, reward and DPO models
   are then compared with 1-process runs with twice the batch: the weights agree to 1e-5.
2. A DPO run is cut after its sharded step-1 checkpoint and resumed under FSDP: it ends with the weights of
   the uninterrupted run. A sharded checkpoint resumed on one (unsharded) process is refused in one line.
"""

from __future__ import annotations

import json
import os
import shutil
import sys

import pytest

from cli.main import main
from tests.distributed.test_launch import TRAINING, _max_diff, accelerate_config, check_equals_one_process, \
    cut_after_first_checkpoint, launch_pipeline, run_launch


@pytest.fixture(scope="module")
def pipeline_fsdp(tmp_path_factory):
    return launch_pipeline(tmp_path_factory.mktemp("fsdp"), "fsdp_cpu.yaml")


def test_every_stage_runs_sharded_and_saves_plain_hf_directories(pipeline_fsdp):
    import torch
    from safetensors.torch import load_file
    from transformers import AutoModelForCausalLM, AutoModelForSequenceClassification

    out, _ = pipeline_fsdp
    statuses = {s["name"]: s["status"] for s in json.loads((out / "pipeline.json").read_text())["stages"]}
    assert set(statuses.values()) == {"ran"} and {"sft", "reward", "ppo", "dpo"} <= set(statuses)
    for stage in TRAINING:
        summary = json.loads((out / stage / "summary.json").read_text())
        assert summary["num_processes"] == 2 and summary["steps"] == summary["total_steps"], stage
        ckpt = sorted((out / stage / "checkpoints").iterdir())[-1]
        state = json.loads((ckpt / "trainer_state.json").read_text())
        assert state["distributed_type"] == "DistributedType.FSDP", stage
        # sharded: one torch.distributed.checkpoint file per process for the weights and the optimizer state,
        # no full copy of the weights
        for part in ("pytorch_model_fsdp_0", "optimizer_0"):
            assert {p.name for p in (ckpt / part).glob("*.distcp")} == {"__0_0.distcp", "__1_0.distcp"}, (stage, part)
        assert not list(ckpt.glob("model*.safetensors")), stage
    # the final models: plain HF directories (the keys a single process saves: tied lm_head left out), loadable
    base = load_file(str(out / "base" / "model.safetensors"))
    for stage in ("sft", "ppo", "dpo", "ppo/models/step-0000001", "dpo/models/step-0000002"):
        weights = load_file(str(out / stage / "model.safetensors"))
        assert weights.keys() == base.keys() and all(type(w) is torch.Tensor for w in weights.values()), stage
        model = AutoModelForCausalLM.from_pretrained(str(out / stage))
        assert model.get_output_embeddings().weight.data_ptr() == model.get_input_embeddings().weight.data_ptr()
    for stage in ("reward", "ppo/critic"):
        model = AutoModelForSequenceClassification.from_pretrained(str(out / stage))
        assert model.config.num_labels == 1, stage


@pytest.mark.parametrize("stage", ["sft", "reward", "dpo"])
def test_sharded_training_equals_one_process_with_twice_the_batch(pipeline_fsdp, tmp_path, stage):
    # FSDP reduce-scatters (averages) the gradients where DDP all-reduces them: the same update
    check_equals_one_process(pipeline_fsdp[0], stage, tmp_path)


def test_sharded_checkpoint_resumes_under_fsdp_and_is_refused_unsharded(pipeline_fsdp, tmp_path, capsys):
    out, _ = pipeline_fsdp
    run = cut_after_first_checkpoint(out / "dpo", tmp_path / "dpo")

    # on one process the sharded state cannot be loaded: one line, before anything is loaded
    assert main(["dpo", "--config", str(run / "config.yaml"), "--resume", "--threads", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("error:") and "FSDP" in err and "resume with" in err

    cmd = [sys.executable, "-m", "accelerate.commands.launch", "--config_file",
           str(accelerate_config(tmp_path / "acc.yaml", "fsdp_cpu.yaml")), "-m", "cli.main", "dpo", "--config",
           str(run / "config.yaml"), "--resume"]
    def recut() -> None:  # a retry resumes the same cut run, not the one the first try finished
        shutil.rmtree(run)
        cut_after_first_checkpoint(out / "dpo", run)

    proc = run_launch(cmd, timeout=400, env={**os.environ, "RLHF_THREADS": "1"}, reset=recut)
    assert proc.returncode == 0, proc.stderr[-4000:]
    summary = json.loads((run / "summary.json").read_text())
    assert summary["resumed_from"].endswith("step-0000001") and summary["steps"] == 2
    assert _max_diff(out / "dpo", run) < 1e-6  # the resumed run ends where the uninterrupted one did
