"""Every LM stage under `accelerate launch` with 2 CPU processes (gloo), in two launches (start-up is 5-10 s):

1. ``accelerate launch --config_file multi_cpu.yaml -m cli.main pipeline`` runs task, pretrain, SFT,
   preferences, reward, PPO, DPO, evaluation and the report stage by stage on 2 processes. Its SFT, reward
   and DPO models are then compared with 1-process runs (in this pytest process) that use twice the batch
   on the same data order: the weights agree to 1e-5. Only one set of output files is written.
2. ``rlhf sft --resume --accelerate_config FILE`` continues a 1-process checkpoint on 2 processes (the CLI
   re-executes itself under accelerate launch). The reverse, a 2-process checkpoint resumed on 1 process,
   runs in-process.
"""

from __future__ import annotations

import json
import math
import shutil
import socket
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest
import yaml

from cli.main import main
from rl_core.infra.runs import read_metrics

REPO = Path(__file__).resolve().parents[2]
PIPELINE = REPO / "tests" / "distributed" / "pipeline_2proc.yaml"
TRAINING = ("base", "sft", "reward", "ppo", "dpo")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def accelerate_config(path: Path, name: str = "multi_cpu.yaml") -> Path:
    """configs/accelerate/``name`` with a free main_process_port (tests may run beside other runs)."""
    cfg = yaml.safe_load((REPO / "configs" / "accelerate" / name).read_text())
    cfg["main_process_port"] = _free_port()
    path.write_text(yaml.safe_dump(cfg))
    return path


def _weights(run_dir: Path) -> dict:
    from safetensors.torch import load_file

    return load_file(str(run_dir / "model.safetensors"))


def _max_diff(a: Path, b: Path) -> float:
    wa, wb = _weights(a), _weights(b)
    assert wa.keys() == wb.keys()
    return max(float((wa[k] - wb[k]).abs().max()) for k in wa)


# An intermittent std::terminate in one worker as it exits, after its work is done and saved, under FSDP2 on gloo
# (seen twice in this project's CI runs: the ppo_update test, then the FSDP resume test; not reproduced in 10 runs
# of the former). The launch is run once more from a clean start, and that run must pass.
EXIT_ABORT = "terminate called without an active exception"


def run_launch(cmd: list[str], *, timeout: int, env: dict | None = None,
               reset: Callable[[], None] | None = None) -> subprocess.CompletedProcess:
    """``subprocess.run`` of an ``accelerate launch`` command from the repository, retried once on
    :data:`EXIT_ABORT` after ``reset()`` restores what the first try changed (its outputs, a run it resumed)."""
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=timeout, env=env)
    if proc.returncode != 0 and EXIT_ABORT in proc.stderr:
        if reset is not None:
            reset()
        proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=timeout, env=env)
    return proc


def launch_pipeline(root: Path, config: str = "multi_cpu.yaml") -> tuple[Path, str]:
    """The tiny pipeline (pipeline_2proc.yaml) under ``accelerate launch`` with configs/accelerate/``config``."""
    out = root / "run"
    cmd = [sys.executable, "-m", "accelerate.commands.launch", "--config_file",
           str(accelerate_config(root / "acc.yaml", config)), "-m", "cli.main", "pipeline", "--config", str(PIPELINE),
           "--output_dir", str(out)]
    proc = run_launch(cmd, timeout=500, reset=lambda: shutil.rmtree(out, ignore_errors=True))
    assert proc.returncode == 0, proc.stderr[-4000:]
    return out, proc.stderr


def check_equals_one_process(out: Path, stage: str, tmp_path: Path) -> float:
    """Run ``stage`` of a 2-process pipeline again on 1 process with twice the batch; assert the weights agree
    to 1e-5 and the logged losses to 1e-5 (relative). Returns the max abs weight difference."""
    cfg = yaml.safe_load((out / stage / "config.yaml").read_text())
    cfg["batch_size"] *= 2
    cfg["output_dir"] = str(tmp_path / "one")
    (tmp_path / "one.yaml").write_text(yaml.safe_dump(cfg))
    assert main([stage, "--config", str(tmp_path / "one.yaml"), "--threads", "1"]) == 0
    assert json.loads((tmp_path / "one" / "summary.json").read_text())["num_processes"] == 1
    start = Path(cfg["model"])
    if stage != "reward":  # (the reward model's head is new: nothing to compare the start with)
        assert _max_diff(start, out / stage) > 1e-4, "training did not move the weights"
    diff = _max_diff(tmp_path / "one", out / stage)
    assert diff < 1e-5
    one = [r["train/loss"] for r in read_metrics(tmp_path / "one") if "train/loss" in r]
    two = [r["train/loss"] for r in read_metrics(out / stage) if "train/loss" in r]
    assert one == pytest.approx(two, rel=1e-5)  # the logged loss is the global mean too
    return diff


def cut_after_first_checkpoint(stage_dir: Path, run: Path) -> Path:
    """A copy of a finished 2-step run ``stage_dir`` at ``run``, as if killed after its step-1 checkpoint (the
    step-2 checkpoint and summary.json gone, config.yaml pointing at the copy). Returns ``run``."""
    shutil.copytree(stage_dir, run)
    shutil.rmtree(run / "checkpoints" / "step-0000002")
    (run / "summary.json").unlink()
    cfg = yaml.safe_load((run / "config.yaml").read_text())
    cfg["output_dir"] = str(run)
    (run / "config.yaml").write_text(yaml.safe_dump(cfg, sort_keys=False))
    return run


@pytest.fixture(scope="module")
def pipeline_2proc(tmp_path_factory):
    return launch_pipeline(tmp_path_factory.mktemp("dist"))


def test_every_stage_runs_on_two_processes_and_writes_one_set_of_outputs(pipeline_2proc):
    out, log = pipeline_2proc
    statuses = {s["name"]: s["status"] for s in json.loads((out / "pipeline.json").read_text())["stages"]}
    assert set(statuses) == {"task", "base", "sft", "prefs", "reward", "ppo", "dpo", "eval", "report"}
    assert set(statuses.values()) == {"ran"}
    assert (out / "report.md").is_file() and (out / "eval" / "eval.json").is_file()
    # only the main process prints and writes
    assert log.count("# rlhf pipeline: resolved config") == 1 and log.count("[pipeline 3/9] sft: done") == 1
    for stage in TRAINING:
        summary = json.loads((out / stage / "summary.json").read_text())
        assert summary["num_processes"] == 2 and summary["steps"] == summary["total_steps"], stage
        lines = (out / stage / "metrics.jsonl").read_text().splitlines()
        assert len(lines) == len(set(lines)), f"{stage}: duplicated metrics rows"
        rows = read_metrics(out / stage)
        assert [r["step"] for r in rows if "train/loss" in r] == list(range(1, summary["steps"] + 1)), stage
        assert all(math.isfinite(r["train/loss"]) for r in rows if "train/loss" in r), stage
        ckpt = sorted((out / stage / "checkpoints").iterdir())[-1]
        state = json.loads((ckpt / "trainer_state.json").read_text())
        assert state["num_processes"] == 2
        # one model and optimizer state (the main process's), one RNG file per process
        assert {p.name for p in ckpt.glob("random_states_*.pkl")} == {"random_states_0.pkl", "random_states_1.pkl"}
        assert len(list(ckpt.glob("model*.safetensors"))) == 1
    assert not [p for p in out.rglob(".tmp-*")], "half-written files left behind"
    ppo = json.loads((out / "ppo" / "summary.json").read_text())
    assert math.isfinite(ppo["final_eval"]["eval/score"]) and ppo["eval_curve"][0]["step"] == 0


@pytest.mark.parametrize("stage", ["sft", "reward", "dpo"])
def test_two_processes_equal_one_process_with_twice_the_batch(pipeline_2proc, tmp_path, stage):
    # The 2-process stage used batch_size b per process; one process with 2b sees the same examples per step
    # (the order is a function of seed and epoch; accelerate deals batch j to process j % 2). SFT's loss is
    # normalised by the global target-token count, reward and DPO losses are means over equally many pairs,
    # and DPO's reference log-probs were computed half on each process then gathered.
    check_equals_one_process(pipeline_2proc[0], stage, tmp_path)


def test_resume_on_another_number_of_processes(pipeline_2proc, tmp_path, capsys):
    out, _ = pipeline_2proc
    # (a) a 2-process DPO checkpoint continued on 1 process (in-process): step 1 of 2 -> 2 batches consumed
    run = cut_after_first_checkpoint(out / "dpo", tmp_path / "dpo")
    assert main(["dpo", "--config", str(run / "config.yaml"), "--resume", "--threads", "1"]) == 0
    summary = json.loads((run / "summary.json").read_text())
    assert summary["num_processes"] == 1 and summary["steps"] == 2
    assert summary["resumed_from"].endswith("step-0000001")
    assert "checkpoint of 2 process(es) on 1" in capsys.readouterr().err

    # (b) a 1-process SFT checkpoint continued on 2 processes through --accelerate_config (one launch)
    sft = tmp_path / "sft"
    args = ["sft", "--model", str(out / "base"), "--train_data", str(out / "task" / "sft_train.jsonl"),
            "--eval_data", str(out / "task" / "sft_test.jsonl"), "--max_eval_examples", "8", "--output_dir", str(sft),
            "--batch_size", "4", "--max_steps", "4", "--save_every", "2", "--keep_checkpoints", "3",
            "--log_every", "1", "--max_length", "48", "--tensorboard", "false"]
    assert main([*args, "--threads", "1"]) == 0
    shutil.rmtree(sft / "checkpoints" / "step-0000004")  # as if killed after the step-2 checkpoint
    (sft / "summary.json").unlink()
    capsys.readouterr()
    assert main([*args, "--resume", "--accelerate_config", str(accelerate_config(tmp_path / "acc.yaml"))]) == 0
    assert "relaunching under accelerate" in capsys.readouterr().err
    summary = json.loads((sft / "summary.json").read_text())
    assert summary["num_processes"] == 2 and summary["steps"] == 4
    assert summary["resumed_from"].endswith("step-0000002")
    rows = read_metrics(sft)
    assert [r["step"] for r in rows if "train/loss" in r] == [1, 2, 3, 4]
    state = json.loads((sft / "checkpoints" / "step-0000004" / "trainer_state.json").read_text())
    # 2 batches on 1 process = 1 per process on 2, then 2 more steps: 3 batches per process
    assert state["num_processes"] == 2 and state["batch_in_epoch"] == 3
