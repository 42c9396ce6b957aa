"""Output directories: nothing a user does deletes their work, one run per directory, every OS error one line.

* an input (model, data, config file) that IS the output directory, or that ``--overwrite`` would delete because
  it lies inside it, is refused before anything is touched;
* ``--overwrite`` moves the old run aside and deletes it only once the new run has logged its first row: a new
  run that fails before that gets the old one back, byte for byte; one killed before that gets it back at the
  next start in that directory;
* ``output_dir/.lock``: a second run on a directory a live run holds is refused in one line naming the holder's
  PID; a lock left by a killed run is taken over; the lock file goes when the run ends; a launcher's lock passes
  to the processes it launches;
* permission errors, a full disk (with the free space), a name too long, an I/O error: one line each.
"""

from __future__ import annotations

import errno
import os
import shutil
import signal
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

import rl_core.infra.runs as runs
from cli.main import main
from rl_core.infra.config import UserError, option
from tests.reliability import harness
from tests.reliability.conftest import write_jsonl
from tests.reliability.test_bad_input import _with, one_line_error, snapshot


@pytest.fixture
def sft_argv(stage_argv):
    return list(stage_argv["sft"])


@pytest.fixture
def finished(sft_argv, sft_files, tmp_path):
    """A finished 3-step sft run on its own copy of the data: (argv without --output_dir, run dir)."""
    data = tmp_path / "train.jsonl"
    shutil.copyfile(sft_files["train"], data)
    run = tmp_path / "run"
    argv = _with(_with(sft_argv, "--train_data", str(data)), "--max_steps", "3")
    assert main([*argv, "--output_dir", str(run)]) == 0
    assert not (run / runs.LOCK_FILE).exists()  # released at the end
    return argv, run


def no_leftovers(run: Path) -> None:
    left = [p.name for p in run.iterdir() if p.name in (runs.ASIDE_DIR, ".overwritten-run.partial", runs.LOCK_FILE)]
    assert not left, left


# ----------------------------------------------------------------------------- inputs are never deleted
def test_model_that_is_the_output_dir_is_refused(sft_argv, tiny_model_dir, tmp_path, capsys):
    model = tmp_path / "model"
    shutil.copytree(tiny_model_dir, model)
    before = snapshot(model)
    for extra in ([], ["--overwrite"], ["--resume"]):
        argv = [*_with(sft_argv, "--model", str(model)), "--output_dir", str(model), *extra]
        one_line_error(main(argv), capsys, f"model {model} is the output_dir")
    assert snapshot(model) == before


@pytest.mark.parametrize("field", ["--model", "--train_data", "--eval_data"])
def test_overwrite_refuses_an_input_inside_the_output_dir(field, finished, tiny_model_dir, sft_files, tmp_path,
                                                          capsys):
    argv, run = finished
    src = Path({"--model": tiny_model_dir, "--train_data": sft_files["train"], "--eval_data": sft_files["test"]}[field])
    inside = run / "inputs" / src.name
    inside.parent.mkdir()
    shutil.copytree(src, inside) if Path(src).is_dir() else shutil.copyfile(src, inside)
    before = snapshot(run)
    capsys.readouterr()
    code = main([*_with(argv, field, str(inside)), "--output_dir", str(run), "--overwrite"])
    one_line_error(code, capsys, f"--overwrite would delete {field[2:]} {inside}", f"inside output_dir {run}")
    assert snapshot(run) == before
    no_leftovers(run)


# ----------------------------------------------------------------------------- --overwrite is undoable
def test_overwrite_that_fails_before_it_starts_gives_the_old_run_back(finished, tmp_path, capsys):
    argv, run = finished
    before = snapshot(run)
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"prompt": "the movie was", "completion": "great ."}\n{"prompt": \n')
    capsys.readouterr()
    code = main([*_with(argv, "--train_data", str(bad)), "--output_dir", str(run), "--overwrite"])
    one_line_error(code, capsys, f"{bad} line 2: malformed JSON", f"the previous run in {run} is back in place")
    assert snapshot(run) == before  # the old run, byte for byte, and nothing of the new one
    no_leftovers(run)


def test_overwrite_deletes_the_old_run_once_the_new_one_has_started(finished, monkeypatch, capsys):
    argv, run = finished
    old_rows = harness.metric_rows(run)
    real_log = runs.MetricsLogger.log

    def fail_at_step_2(self, metrics, step):
        if step == 2:
            raise UserError("sft: injected failure at step 2")
        return real_log(self, metrics, step)

    monkeypatch.setattr(runs.MetricsLogger, "log", fail_at_step_2)
    capsys.readouterr()
    one_line_error(main([*argv, "--output_dir", str(run), "--overwrite"]), capsys, "injected failure at step 2")
    monkeypatch.undo()
    no_leftovers(run)  # the new run had started (a row at step 1): the old one is gone, not put back
    assert [r["step"] for r in harness.metric_rows(run)] == [0, 1]  # the first evaluation, then step 1
    assert not (run / "summary.json").exists()
    # and an --overwrite that succeeds leaves the new run alone
    assert main([*_with(argv, "--max_steps", "2"), "--output_dir", str(run), "--overwrite"]) == 0
    no_leftovers(run)
    rows = harness.metric_rows(run)
    assert rows != old_rows and max(r["step"] for r in rows) == 2


@dataclass
class Toy:
    output_dir: str = option("runs/toy", "where")
    lr: float = option(0.1, "lr")


def test_overwrite_killed_before_the_new_run_started_is_restored_at_the_next_start(tmp_path):
    out = tmp_path / "run"
    cfg = Toy(output_dir=str(out))
    runs.prepare_output_dir(out, cfg)
    (out / "metrics.jsonl").write_text('{"step": 1}\n')
    (out / "checkpoints").mkdir()
    (out / "checkpoints" / "state.bin").write_bytes(b"old")
    runs.end_runs(True)
    before = snapshot(out)
    # the --overwrite run: moved aside, wrote its config, then "killed" (no end_runs; its lock dies with it)
    runs.prepare_output_dir(out, cfg, overwrite=True)
    assert (out / runs.ASIDE_DIR / "metrics.jsonl").exists() and not (out / "metrics.jsonl").exists()
    runs._pending.clear()
    runs.release_output_dirs()
    runs.prepare_output_dir(out, cfg, resume=True)  # the next start in that directory puts the old run back
    runs.end_runs(True)
    assert snapshot(out) == before
    no_leftovers(out)
    # killed while moving: the partial directory goes back too
    partial = out / ".overwritten-run.partial"
    partial.mkdir()
    os.rename(out / "checkpoints", partial / "checkpoints")
    runs.prepare_output_dir(out, cfg, resume=True)
    runs.end_runs(True)
    assert snapshot(out) == before


# ----------------------------------------------------------------------------- one run per directory
HOLDER = ("import subprocess, sys, time\n"
          "from rl_core.infra.runs import lock_output_dir\n"
          "print(lock_output_dir(sys.argv[1]), flush=True)\n"
          "if len(sys.argv) > 2:  # a process this one launches, as `accelerate launch` would\n"
          "    child = 'import sys; from rl_core.infra.runs import lock_output_dir; print(lock_output_dir(sys.argv[1]))'\n"
          "    print(subprocess.run([sys.executable, '-c', child, sys.argv[1]], capture_output=True, text=True)"
          ".stdout.strip(), flush=True)\n"
          "time.sleep(600)\n")


def start_holder(out: Path, *extra: str) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if k != runs.LOCKS_ENV}
    env["PYTHONPATH"] = str(harness.REPO)
    proc = subprocess.Popen([sys.executable, "-c", HOLDER, str(out), *extra], stdout=subprocess.PIPE, text=True,
                            env=env, cwd=harness.REPO)
    assert proc.stdout.readline().strip() == "taken"
    return proc


def test_a_second_run_is_refused_naming_the_holder(finished, capsys):
    argv, run = finished
    before = snapshot(run)
    holder = start_holder(run)
    try:
        capsys.readouterr()
        for extra in (["--resume"], ["--overwrite"], []):
            one_line_error(main([*argv, "--output_dir", str(run), *extra]), capsys,
                           f"output_dir {run} is in use by another run (pid {holder.pid}")
        assert snapshot(run) == {**before, runs.LOCK_FILE: snapshot(run)[runs.LOCK_FILE]}
    finally:
        holder.kill()
        holder.wait()
    # killed: its .lock (naming a dead PID) is left behind, and is stale
    assert (run / runs.LOCK_FILE).read_text().strip() == str(holder.pid)
    assert main([*argv, "--output_dir", str(run), "--resume"]) == 0
    no_leftovers(run)


def test_the_lock_passes_to_launched_processes_only(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    holder = start_holder(out, "launch")
    try:
        assert holder.stdout.readline().strip() == "inherited"  # its child (launched with its environment)
        with pytest.raises(UserError, match=f"in use by another run \\(pid {holder.pid}"):
            runs.lock_output_dir(out)  # this process is no descendant of it
    finally:
        holder.kill()
        holder.wait()


def test_two_runs_started_at_once_on_one_directory(sft_argv, tmp_path):
    """The issue's case: two runs at once interleaved their metrics (steps 0..4, 0..4 in one file)."""
    run = tmp_path / "run"
    argv = [*_with(sft_argv, "--max_steps", "4"), "--output_dir", str(run)]
    kids = [harness.Child(argv, cwd=tmp_path, log=tmp_path / f"run{i}.log") for i in range(2)]
    outs = [k.wait() for k in kids]
    codes = sorted(o.exitcode for o in outs)
    assert codes == [0, 2], [o.log[-2000:] for o in outs]
    loser = next(o for o in outs if o.exitcode == 2)
    assert "is in use by another run (pid" in loser.log.strip().splitlines()[-1]
    steps = [r["step"] for r in harness.metric_rows(run) if "train/loss" in r]
    assert steps == sorted(set(steps)), steps  # one run's rows, once each
    no_leftovers(run)


# ----------------------------------------------------------------------------- OS errors, one line each
def test_output_dir_that_may_not_be_created(sft_argv, tmp_path, monkeypatch, capsys):
    out = tmp_path / "locked" / "run"
    real_mkdir = os.mkdir

    def denied(path, *a, **k):
        if Path(path) == out.parent:
            raise PermissionError(errno.EACCES, "Permission denied", str(path))
        return real_mkdir(path, *a, **k)

    monkeypatch.setattr(os, "mkdir", denied)
    one_line_error(main([*sft_argv, "--output_dir", str(out)]), capsys, f"cannot create output_dir {out}",
                   "Permission denied", "may not access it")


def test_output_dir_name_too_long(sft_argv, tmp_path, capsys):
    out = tmp_path / ("x" * 300)
    one_line_error(main([*sft_argv, "--output_dir", str(out)]), capsys, "cannot create output_dir",
                   "File name too long")


def test_unreadable_config_and_data_files(sft_argv, sft_files, tmp_path, monkeypatch, capsys):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("lr: 0.001\n")
    data = tmp_path / "train.jsonl"
    shutil.copyfile(sft_files["train"], data)
    real = Path.read_text

    def denied(self, *a, **k):
        if self in (cfg, data):  # what `chmod 000` does for another user than root
            raise PermissionError(errno.EACCES, "Permission denied", str(self))
        return real(self, *a, **k)

    monkeypatch.setattr(Path, "read_text", denied)
    one_line_error(main(["sft", "--config", str(cfg), "--output_dir", str(tmp_path / "a")]), capsys,
                   f"{cfg}: Permission denied")
    one_line_error(main([*_with(sft_argv, "--train_data", str(data)), "--output_dir", str(tmp_path / "b")]), capsys,
                   f"{data}: Permission denied")


@pytest.mark.parametrize("err, needles", [
    (errno.ENOSPC, ["could not write", "metrics.jsonl", "No space left on device", "free there"]),
    (errno.EIO, ["metrics.jsonl: Input/output error"]),
    (errno.EROFS, ["could not write", "metrics.jsonl", "Read-only file system"]),
])
def test_os_errors_while_running_are_one_line(err, needles, sft_argv, tmp_path, monkeypatch, capsys):
    real_log = runs.MetricsLogger.log

    def failing(self, metrics, step):
        if step == 2:
            raise OSError(err, os.strerror(err), str(self.path))
        return real_log(self, metrics, step)

    monkeypatch.setattr(runs.MetricsLogger, "log", failing)
    one_line_error(main([*sft_argv, "--output_dir", str(tmp_path / "run")]), capsys, *needles)
    no_leftovers(tmp_path / "run")


def test_free_space_is_measured_where_the_file_was_going(tmp_path):
    text = runs.os_error_text(OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "a" / "b.bin")))
    free = shutil.disk_usage(tmp_path).free
    assert text.startswith("No space left on device; ") and text.endswith(" free there")
    number, unit = text.split("; ")[1].split()[:2]
    scale = {"bytes": 1, "KiB": 1024, "MiB": 1024**2, "GiB": 1024**3}[unit]
    assert abs(float(number) * scale - free) <= 0.06 * free + 1024


def test_sigkill_of_a_run_leaves_a_lock_the_next_run_takes_over(sft_argv, tmp_path):
    run = tmp_path / "run"
    argv = [*sft_argv, "--output_dir", str(run)]
    out = harness.run_until(argv, cwd=tmp_path, log=tmp_path / "k.log",
                            when=harness.checkpoint_reached(run / "checkpoints", 2), sig=signal.SIGKILL)
    assert out.killed and (run / runs.LOCK_FILE).exists()
    assert main([*argv, "--resume"]) == 0
    no_leftovers(run)


# ----------------------------------------------------------------------------- --resume checks its inputs
@dataclass
class ToyInputs:
    output_dir: str = option("runs/toy", "where")
    data: str = option("", "a data file")
    model: str = option("", "a model directory")


def test_resume_refuses_inputs_that_changed_since_the_run_started(tmp_path, capsys):
    data = tmp_path / "d.jsonl"
    data.write_text('{"text": "a"}\n')
    model = tmp_path / "m"
    (model / "checkpoints").mkdir(parents=True)
    (model / "model.safetensors").write_bytes(b"w" * 10)
    (model / "config.json").write_text("{}")
    (model / "checkpoints" / "state.bin").write_text("a checkpoint of the run that made the model")
    out = tmp_path / "run"
    cfg = ToyInputs(str(out), str(data), str(model))

    def resume(**kw):
        try:
            runs.prepare_output_dir(out, cfg, resume=True, record_inputs=True, **kw)
        finally:
            runs.end_runs(True)

    runs.prepare_output_dir(out, cfg, record_inputs=True)
    (out / "metrics.jsonl").write_text('{"step": 1}\n')
    runs.end_runs(True)
    assert sorted(runs._read_json(out / runs.INPUTS_FILE)["inputs"]["model"]["files"]) == ["config.json",
                                                                                        "model.safetensors"]
    resume()  # unchanged
    (model / "checkpoints" / "state.bin").write_text("not part of the model")
    resume()
    data.write_text('{"text": "b"}\n')
    with pytest.raises(UserError, match=f"--resume: data: {data} changed \\(same size, different content\\) since "
                                        "the run started; resume on the changed input with --resume_changed_inputs"):
        resume()
    data.write_text('{"text": "bb"}\n')
    with pytest.raises(UserError, match="changed \\(14 -> 15 bytes\\)"):
        resume()
    capsys.readouterr()
    resume(accept_changed_inputs=True)  # deliberately: a warning, and the new fingerprints are recorded
    assert "warning: --resume_changed_inputs: data:" in capsys.readouterr().err
    resume()
    (model / "model.safetensors").write_bytes(b"w" * 5)
    with pytest.raises(UserError, match=f"model: {model / 'model.safetensors'} changed \\(10 -> 5 bytes\\)"):
        resume()
    (model / "model.safetensors").write_bytes(b"w" * 10)
    (model / "model-00002.safetensors").write_bytes(b"w")
    with pytest.raises(UserError, match="model-00002.safetensors is new"):
        resume()
    (model / "model-00002.safetensors").unlink()
    data.unlink()
    with pytest.raises(UserError, match="data .* is gone"):
        resume()


def test_resume_on_changed_training_data_through_the_cli(finished, tmp_path, capsys):
    argv, run = finished
    data = Path(argv[argv.index("--train_data") + 1])
    before = snapshot(run)
    data.write_text(data.read_text() + '{"prompt": "the plot", "completion": "was fine ."}\n')
    capsys.readouterr()
    one_line_error(main([*argv, "--output_dir", str(run), "--resume"]), capsys,
                   f"--resume: train_data: {data} changed (", "--resume_changed_inputs")
    assert snapshot(run) == before
    assert main([*argv, "--output_dir", str(run), "--resume", "--resume_changed_inputs"]) == 0
    assert "warning: --resume_changed_inputs: train_data:" in capsys.readouterr().err


def test_overwrite_refuses_a_config_file_inside_the_output_dir(finished, capsys):
    argv, run = finished
    before = snapshot(run)
    capsys.readouterr()
    code = main([*argv, "--output_dir", str(run), "--config", str(run / "config.yaml"), "--overwrite"])
    one_line_error(code, capsys, f"--overwrite would delete config {run / 'config.yaml'}")
    assert snapshot(run) == before
