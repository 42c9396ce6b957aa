"""SIGINT / SIGTERM: the run finishes its step, saves a checkpoint, exits with 130 / 143 and a one-line message;
``--resume`` then ends exactly where the uninterrupted run ends.

The engine (every LM stage, and the pipeline through them) and `rlhf control` install handlers that only set a
flag; the loop checks it at each step boundary. A second signal stops at once (the checkpoints are atomic, so
that loses only the current step). Subprocess tests send real signals to CLI children; the in-process tests
send the signal from inside a step, so the step it lands in is exact.
"""

from __future__ import annotations

import json
import os
import signal

import pytest

from cli.main import main
from rl_core.infra.runs import manifest_problem
from tests.reliability import harness
from tests.reliability.conftest import STAGE_PATCHES, assert_same_run, compare_runs

FINALS = {"sft": ["."], "dpo": [".", "models/step-0000006"], "ppo": [".", "critic"], "control": ["checkpoint.pt"],
          "pipeline": ["sft", "reward", "ppo", "dpo"]}
METRICS = {"sft": ["."], "dpo": ["."], "ppo": ["."], "control": ["."], "pipeline": ["sft", "reward", "ppo", "dpo"]}


def _last_line(log: str) -> str:
    lines = [ln for ln in log.strip().splitlines() if ln.strip()]
    return lines[-1] if lines else ""


@pytest.fixture(scope="module", autouse=True)
def _warm_fork_server():
    harness.start_warm()


@pytest.mark.parametrize("stage, sig, watch, after", [
    ("sft", signal.SIGINT, "checkpoints", 2),
    ("dpo", signal.SIGTERM, "checkpoints", 2),
    ("ppo", signal.SIGTERM, "checkpoints", 1),
    ("control", signal.SIGTERM, "checkpoints", 256),
    ("control", signal.SIGINT, "checkpoints", 512),
    ("pipeline", signal.SIGTERM, "ppo/checkpoints", 1),
])
def test_signal_saves_a_checkpoint_exits_128_plus_signal_and_resumes(stage, sig, watch, after, stage_argv,
                                                                      references, tmp_path):
    ref = references(stage)
    run = tmp_path / "run"
    patches = STAGE_PATCHES.get(stage, ())
    argv = [*stage_argv[stage], "--output_dir", str(run)]
    o = harness.run_until(argv, cwd=tmp_path, log=tmp_path / "signalled.log", sig=sig, patches=patches,
                          when=harness.checkpoint_reached(run / watch, after))
    assert o.exitcode == 128 + sig, o.log[-3000:]
    line = _last_line(o.log)
    name = signal.Signals(sig).name
    assert line.startswith("interrupted: ") and f"stopped by {name}" in line and "--resume" in line, line
    assert "Traceback" not in o.log
    # the checkpoint it names is complete, at or after the step the signal arrived in
    path = line.split("checkpoint ")[1].split(" saved")[0]
    ckpt = tmp_path / path if not os.path.isabs(path) else harness.Path(path)
    manifest = ckpt / "manifest.json" if ckpt.is_dir() else ckpt.with_suffix(".json")
    assert manifest_problem(manifest) is None
    assert harness.latest_step(run / watch) >= after
    # --resume finishes the run: the same final weights and metrics as the uninterrupted one
    final = harness.run_cli([*argv, "--resume"], cwd=tmp_path, log=tmp_path / "resumed.log", patches=patches)[0]
    assert final.exitcode == 0, final.log[-3000:]
    assert_same_run(compare_runs(ref.run, run, FINALS[stage], METRICS[stage]))


# ----------------------------------------------------------------------------- in-process, exact step
def _signal_inside(monkeypatch, module, attr, at_call: int, signals: int = 1, sig: int = signal.SIGTERM):
    """Wrap ``module.attr`` so that its ``at_call``-th call sends ``sig`` to this process (``signals`` times)."""
    original = getattr(module, attr)
    calls = {"n": 0}

    def wrapped(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == at_call:
            for _ in range(signals):
                os.kill(os.getpid(), sig)
        return original(*args, **kwargs)

    monkeypatch.setattr(module, attr, wrapped)
    return calls


def test_sigterm_in_step_3_checkpoints_step_3_and_restores_handlers(stage_argv, references, tmp_path, monkeypatch,
                                                                   capsys):
    import rlhf.commands.sft

    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    run = tmp_path / "run"
    argv = [*stage_argv["sft"], "--output_dir", str(run)]
    _signal_inside(monkeypatch, rlhf.commands.sft, "lm_loss", at_call=3)  # one micro-batch per step: call 3 = step 3
    assert main(argv) == 143
    err = capsys.readouterr().err.strip().splitlines()
    assert any("SIGTERM received: saving a checkpoint at the end of this step" in ln for ln in err)
    assert err[-1].startswith("interrupted: sft: stopped by SIGTERM after step 3; checkpoint ")
    assert harness.checkpoint_steps(run / "checkpoints")[-1] == 3
    assert not (run / "model.safetensors").exists()  # stopped before the final save
    assert {s: signal.getsignal(s) for s in before} == before  # the process's handlers are back
    monkeypatch.undo()
    assert main([*argv, "--resume"]) == 0
    assert_same_run(compare_runs(references("sft").run, run, ["."], ["."]))


def test_second_signal_stops_at_once_and_the_last_checkpoint_resumes(stage_argv, references, tmp_path, monkeypatch,
                                                                      capsys):
    import rlhf.commands.sft

    run = tmp_path / "run"
    argv = [*stage_argv["sft"], "--output_dir", str(run)]
    _signal_inside(monkeypatch, rlhf.commands.sft, "lm_loss", at_call=4, signals=2)
    assert main(argv) == 143
    err = capsys.readouterr().err.strip().splitlines()
    assert "stopped by a second SIGTERM" in err[-1]
    assert harness.checkpoint_steps(run / "checkpoints")[-1] == 3  # step 4 was abandoned mid-way
    monkeypatch.undo()
    assert main([*argv, "--resume"]) == 0
    assert_same_run(compare_runs(references("sft").run, run, ["."], ["."]))


def test_control_sigint_in_an_update_checkpoints_that_update(stage_argv, references, tmp_path, monkeypatch, capsys):
    import rl_core.control.train as train

    run = tmp_path / "run"
    argv = [*stage_argv["control"], "--output_dir", str(run)]
    _signal_inside(monkeypatch, train, "ppo_update", at_call=3, sig=signal.SIGINT)  # the 3rd update
    assert main(argv) == 130
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("interrupted: control: stopped by SIGINT at env step ")
    env_step = int(err[-1].split("at env step ")[1].split(";")[0])
    assert 256 < env_step <= 384 and harness.checkpoint_steps(run / "checkpoints")[-1] == env_step
    monkeypatch.undo()
    assert main([*argv, "--resume"]) == 0
    assert_same_run(compare_runs(references("control").run, run, ["checkpoint.pt"], ["."]))


# ----------------------------------------------------------------------------- two processes
def _worker_pids(marker: str, rank: int) -> list[int]:
    """Pids of `accelerate launch` workers whose command line holds ``marker`` and whose LOCAL_RANK is ``rank``."""
    pids = []
    for d in harness.Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            env = (d / "environ").read_bytes().split(b"\0")
        except OSError:
            continue
        if marker in cmd and "cli.main" in cmd and f"LOCAL_RANK={rank}".encode() in env:
            pids.append(int(d.name))
    return pids


@pytest.mark.slow
def test_sigterm_to_one_of_two_processes_stops_both_at_the_same_step(stage_argv, tmp_path):
    """Under `accelerate launch` (2 CPU processes) a SIGTERM to rank 1 alone: the flag is summed at the step
    boundary, both ranks checkpoint the same step and stop; the resumed 2-process run equals an uninterrupted one."""
    import subprocess
    import sys
    import time

    from tests.distributed.test_launch import accelerate_config

    def launch(out, *extra):
        acc = accelerate_config(tmp_path / f"acc-{out.name}-{len(extra)}.yaml")
        cmd = [sys.executable, "-m", "accelerate.commands.launch", "--config_file", str(acc), "-m", "cli.main",
               *stage_argv["sft"], "--output_dir", str(out), *extra]
        return subprocess.Popen(cmd, cwd=harness.REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                env={**os.environ, **harness.CHILD_ENV, "PYTHONPATH": str(harness.REPO)})

    ref = tmp_path / "ref"
    p = launch(ref)
    assert p.wait(400) == 0, p.stdout.read()[-3000:]
    run = tmp_path / "run"
    p = launch(run)
    while p.poll() is None and harness.latest_step(run / "checkpoints") < 2:
        time.sleep(0.005)
    for pid in _worker_pids(str(run), rank=1):
        os.kill(pid, signal.SIGTERM)
    code = p.wait(400)
    log = p.stdout.read()
    assert code != 0 and log.count("stopped by SIGTERM after step") >= 1, log[-3000:]
    line = next(ln for ln in log.splitlines() if "interrupted: sft: stopped by SIGTERM after step" in ln)
    step = int(line.split("after step ")[1].split(";")[0])
    assert harness.checkpoint_steps(run / "checkpoints")[-1] == step
    assert manifest_problem(run / "checkpoints" / f"step-{step:07d}" / "manifest.json") is None
    listed = json.loads((run / "checkpoints" / f"step-{step:07d}" / "manifest.json").read_text())["files"]
    assert {"random_states_0.pkl", "random_states_1.pkl"} <= set(listed)  # both ranks' files are in it
    p = launch(run, "--resume")
    assert p.wait(400) == 0, p.stdout.read()[-3000:]
    assert_same_run(compare_runs(ref, run, ["."], ["."]))
