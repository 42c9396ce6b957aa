"""The non-finite guard: a NaN or inf loss (or gradient) never reaches the weights.

With ``on_nonfinite: skip`` the step's update is dropped (a warning says where; ``train/skipped_steps`` or
``train/skipped_minibatches`` counts it) and training goes on; with ``stop`` the run ends with one line naming
the stage, the step and whether the loss or the gradient was non-finite. Either way no checkpoint holds a
non-finite tensor: a checkpoint of non-finite weights (a huge learning rate overflows them) is refused.
The faults are injected by wrapping a stage's loss function so that its k-th call in training (gradients on)
returns NaN (or inf) times the loss.
"""

from __future__ import annotations

import math

import pytest
import torch

from cli.main import main
from rl_core.infra.runs import read_metrics
from tests.reliability import harness


def _poison(monkeypatch, module, attr: str, at_calls: set[int], value: float = float("nan")) -> dict:
    """Make the training calls (gradients enabled) number ``at_calls`` of ``module.attr`` return a non-finite loss.
    The function returns ``(loss, ...)`` or a bare loss tensor."""
    original = getattr(module, attr)
    calls = {"n": 0}

    def wrapped(*args, **kwargs):
        out = original(*args, **kwargs)
        if not torch.is_grad_enabled():
            return out
        calls["n"] += 1
        if calls["n"] in at_calls:
            if isinstance(out, tuple):
                return (out[0] * value, *out[1:])
            return out * value
        return out

    monkeypatch.setattr(module, attr, wrapped)
    return calls


def _all_finite(path) -> bool:
    return all(torch.isfinite(t).all() for t in harness.tensors(path).values() if t.is_floating_point())


def _error_line(capsys) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert sum(ln.startswith("error: ") for ln in lines) == 1, lines[-5:]
    return lines[-1]


# which function to poison per stage, and the training call of step 2 (one call per step; ppo: 2 epochs x 1)
TARGETS = {
    "sft": ("rlhf.commands.sft", "lm_loss", {2}),
    "reward": ("rlhf.commands.reward", "reward_loss", {2}),
    "dpo": ("rlhf.commands.dpo", "dpo_batch_loss", {2}),
    "ppo": ("rl_core.ppo", "ppo_clip_loss", {3}),
}


@pytest.mark.parametrize("stage, value", [("sft", math.nan), ("sft", math.inf), ("reward", math.nan),
                                          ("reward", math.inf), ("dpo", math.nan), ("ppo", math.nan)])
def test_nonfinite_loss_skips_the_update(stage, value, stage_argv, tmp_path, monkeypatch, capsys):
    import importlib

    module, attr, calls = TARGETS[stage]
    _poison(monkeypatch, importlib.import_module(module), attr, calls, value)
    run = tmp_path / "run"
    argv = [*stage_argv[stage], "--output_dir", str(run), "--keep_checkpoints", "10", "--on_nonfinite", "skip"]
    assert main(argv) == 0
    err = capsys.readouterr().err
    if stage == "ppo":
        assert "warning: ppo: non-finite loss or gradient (grad norm nan) at step 2; minibatch update skipped" in err
        rows = [r for r in read_metrics(run) if "train/skipped_minibatches" in r]
        assert rows[-1]["train/skipped_minibatches"] >= 1  # the poisoned minibatch's update was dropped
    else:
        assert f"warning: {stage}: non-finite loss at step 2 (epoch" in err and "update skipped" in err, err[-2000:]
        row = next(r for r in read_metrics(run) if r["step"] == 2 and "train/skipped_steps" in r)
        assert row["train/skipped_steps"] == 1
        # step 2 changed nothing: its checkpoint holds step 1's weights
        a, b = (harness.tensors(run / "checkpoints" / f"step-000000{i}") for i in (1, 2))
        assert harness.bitwise_equal(a, b)
    for ckpt in (run / "checkpoints").iterdir():
        assert _all_finite(ckpt), ckpt
    assert _all_finite(run), stage


@pytest.mark.parametrize("stage", list(TARGETS))
def test_nonfinite_loss_stops_with_where(stage, stage_argv, tmp_path, monkeypatch, capsys):
    import importlib

    module, attr, calls = TARGETS[stage]
    _poison(monkeypatch, importlib.import_module(module), attr, calls)
    run = tmp_path / "run"
    assert main([*stage_argv[stage], "--output_dir", str(run), "--on_nonfinite", "stop"]) == 2
    line = _error_line(capsys)
    if stage == "ppo":
        assert line.startswith("error: ppo: non-finite loss or gradient (grad norm nan) at step 2"), line
    else:
        assert line.startswith(f"error: {stage}: non-finite loss at step 2 (epoch 0"), line
    assert "on_nonfinite: skip" in line
    assert harness.checkpoint_steps(run / "checkpoints") == [1]  # nothing of step 2 was saved
    assert _all_finite(run / "checkpoints" / "step-0000001")
    assert not (run / "model.safetensors").exists()


@pytest.mark.parametrize("mode", ["skip", "stop"])
def test_control_nonfinite_loss(mode, stage_argv, tmp_path, monkeypatch, capsys):
    import rl_core.ppo

    _poison(monkeypatch, rl_core.ppo, "ppo_clip_loss", {5})  # 2 epochs x 2 minibatches per update: update 2
    run = tmp_path / "run"
    code = main([*stage_argv["control"], "--output_dir", str(run), "--on_nonfinite", mode])
    if mode == "stop":
        assert code == 2
        line = _error_line(capsys)
        assert line.startswith("error: control: non-finite loss or gradient (grad norm nan) at update 2 (env step ")
        assert not (run / "checkpoint.pt").exists()
    else:
        assert code == 0
        assert "minibatch update skipped" in capsys.readouterr().err
        rows = [r for r in read_metrics(run) if "optim/skipped_minibatches" in r]
        assert len(rows) == 1 and rows[0]["optim/skipped_minibatches"] == 1
        assert _all_finite(run / "checkpoint.pt")
    for ckpt in (run / "checkpoints").glob("step_*.pt"):
        assert _all_finite(ckpt)


def test_nonfinite_weights_are_never_checkpointed(stage_argv, tmp_path, monkeypatch, capsys):
    """Weights that became non-finite in an update with finite gradients (an overflow) are refused at the next
    checkpoint: the run stops, naming the parameter and step, and the last checkpoint is the good step 1."""
    import rlhf.engine

    original = rlhf.engine.Run.optimizer_step

    def overflowing_step(self, model, *args, **kwargs):
        out = original(self, model, *args, **kwargs)
        if self.step == 2:
            with torch.no_grad():
                next(self.accelerator.unwrap_model(model).parameters()).fill_(float("inf"))
        return out

    monkeypatch.setattr(rlhf.engine.Run, "optimizer_step", overflowing_step)
    run = tmp_path / "run"
    assert main([*stage_argv["sft"], "--output_dir", str(run)]) == 2
    line = _error_line(capsys)
    assert line.startswith("error: sft: parameter ") and "is non-finite at step 2; checkpoint not written" in line
    assert harness.checkpoint_steps(run / "checkpoints") == [1]
    assert _all_finite(run / "checkpoints" / "step-0000001")
    assert not (run / "model.safetensors").exists()


@pytest.mark.parametrize("stage", ["sft", "dpo"])
def test_a_run_whose_every_step_was_skipped_exits_non_zero(stage, stage_argv, tmp_path, monkeypatch, capsys):
    """No silent failure (the issue's `dpo --beta inf`, which the config now refuses): fewer steps than the
    ten-in-a-row stop, every one skipped, used to exit 0 with an unchanged model."""
    import importlib

    module, attr, _ = TARGETS[stage]
    _poison(monkeypatch, importlib.import_module(module), attr, set(range(1, 100)))
    run = tmp_path / "run"
    code = main([*stage_argv[stage], "--output_dir", str(run), "--max_steps", "3", "--on_nonfinite", "skip"])
    line = _error_line(capsys)
    assert code == 2 and line.startswith(f"error: {stage}: every one of the 3 steps was skipped"), line
