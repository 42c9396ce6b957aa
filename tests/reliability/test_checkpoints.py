"""Atomic, verified checkpoints.

* A checkpoint is written to a temporary name and renamed into place; its manifest (size and checksum of every
  file) is written last, so a checkpoint directory (engine) or file (control) is either complete or
  recognisably not.
* ``--resume`` verifies the newest checkpoint against its manifest; a truncated, altered or incomplete one is
  reported in one line on stderr and the previous one is used (with none usable, the run starts afresh).
* Half-written temporary checkpoints of a killed run are deleted and never resumed from.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest

from cli.main import main
from rl_core.infra.runs import manifest_problem
from tests.reliability import harness
from tests.reliability.conftest import assert_same_run, compare_runs


def _warnings(err: str) -> list[str]:
    return [ln for ln in err.splitlines() if ln.startswith("warning: checkpoint")]


# ----------------------------------------------------------------------------- atomic writes
def test_engine_checkpoint_is_renamed_into_place_with_its_manifest_written_first(stage_argv, tmp_path, monkeypatch):
    run = tmp_path / "run"
    renames, real_replace = [], os.replace

    def spy(src, dst, *a, **k):
        src, dst = Path(src), Path(dst)
        if dst.parent.name == "checkpoints":
            # at the moment of the rename the temporary directory is complete and sealed
            renames.append((src.name, dst.name, manifest_problem(src / "manifest.json"), dst.exists()))
        return real_replace(src, dst, *a, **k)

    monkeypatch.setattr(os, "replace", spy)
    assert main([*stage_argv["sft"], "--output_dir", str(run), "--max_steps", "3"]) == 0
    assert [r[:2] for r in renames] == [(f".tmp-step-000000{i}", f"step-000000{i}") for i in (1, 2, 3)]
    assert all(problem is None and not existed for *_, problem, existed in renames)
    kept = sorted(p.name for p in (run / "checkpoints").iterdir())
    assert kept == ["step-0000002", "step-0000003"]  # keep_checkpoints: 2; no temporary left behind
    listed = set(json.loads((run / "checkpoints" / "step-0000003" / "manifest.json").read_text())["files"])
    assert {"model.safetensors", "optimizer.bin", "custom_checkpoint_0.pkl", "random_states_0.pkl",
            "trainer_state.json"} <= listed


def test_control_checkpoint_file_is_renamed_then_its_manifest_written(stage_argv, tmp_path, monkeypatch):
    # control writes through the shared layer: each step-N directory is renamed into place after its manifest
    run = tmp_path / "run"
    events, real_replace = [], os.replace

    def spy(src, dst, *a, **k):
        if Path(dst).parent.name == "checkpoints":
            events.append((Path(src).name, Path(dst).name, (Path(src) / "manifest.json").is_file()))
        return real_replace(src, dst, *a, **k)

    monkeypatch.setattr(os, "replace", spy)
    assert main([*stage_argv["control"], "--output_dir", str(run), "--total_env_steps", "512"]) == 0
    assert events and all(src == ".tmp-" + dst and sealed for src, dst, sealed in events)
    for p in (run / "checkpoints").glob("step-*"):
        assert (p / "state.pt").is_file() and manifest_problem(p / "manifest.json") is None


def test_half_written_temporary_checkpoint_is_removed_and_never_resumed(stage_argv, references, tmp_path, capsys):
    run = tmp_path / "run"
    argv = [*stage_argv["sft"], "--output_dir", str(run)]
    assert main([*argv, "--max_steps", "6"]) == 0
    # what a run killed while writing step 7 leaves behind
    junk = run / "checkpoints" / ".tmp-step-0000007"
    junk.mkdir()
    (junk / "model.safetensors").write_bytes(b"\0" * 10)
    assert main([*argv, "--resume"]) == 0
    assert not junk.exists()
    assert json.loads((run / "summary.json").read_text())["resumed_from"].endswith("step-0000006")


# ----------------------------------------------------------------------------- damaged checkpoints
def _truncate(p: Path) -> None:
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])


def _flip(p: Path) -> None:
    b = bytearray(p.read_bytes())
    b[len(b) // 2] ^= 0xFF
    p.write_bytes(bytes(b))


DAMAGE = {
    "truncated weights": (lambda d: _truncate(d / "model.safetensors"), "model.safetensors has"),
    "flipped byte in the optimizer state": (lambda d: _flip(d / "optimizer.bin"), "optimizer.bin does not match"),
    "no manifest (incomplete)": (lambda d: (d / "manifest.json").unlink(), "no manifest.json"),
    "trainer state missing": (lambda d: (d / "trainer_state.json").unlink(), "trainer_state.json is missing"),
    "trainer state garbled": (lambda d: (d / "trainer_state.json").write_text("{"), "trainer_state.json has"),
}


@pytest.fixture(scope="module")
def interrupted_sft(stage_argv, tmp_path_factory):
    """An sft run that died after its final checkpoint (step 6) but before its final save: checkpoints 5, 6.
    Its output_dir is relative ("run"), so a copy of it resumes with the same config."""
    import rlhf.engine

    root = tmp_path_factory.mktemp("interrupted_sft")
    run = root / "run"
    mp = pytest.MonkeyPatch()

    def killed(self, *a, **k):
        raise RuntimeError("killed")

    mp.setattr(rlhf.engine.Run, "finish", killed)
    mp.chdir(root)
    try:
        with pytest.raises(RuntimeError, match="killed"):
            main([*stage_argv["sft"], "--output_dir", "run"])
    finally:
        mp.undo()
    assert harness.checkpoint_steps(run / "checkpoints") == [5, 6]
    return run


@pytest.mark.parametrize("damage", list(DAMAGE))
def test_damaged_latest_checkpoint_is_reported_and_the_previous_used(damage, interrupted_sft, stage_argv, references,
                                                                     tmp_path, capsys, monkeypatch):
    run = tmp_path / "run"
    shutil.copytree(interrupted_sft, run)
    monkeypatch.chdir(tmp_path)
    hurt, why = DAMAGE[damage]
    hurt(run / "checkpoints" / "step-0000006")
    capsys.readouterr()
    assert main([*stage_argv["sft"], "--output_dir", "run", "--resume"]) == 0
    warnings = _warnings(capsys.readouterr().err)
    assert len(warnings) == 1, warnings
    assert "step-0000006 is damaged or incomplete (" in warnings[0] and why in warnings[0], warnings[0]
    assert warnings[0].endswith("resuming from step-0000005")
    assert json.loads((run / "summary.json").read_text())["resumed_from"].endswith("step-0000005")
    assert_same_run(compare_runs(references("sft").run, run, ["."], ["."]))


def test_every_checkpoint_damaged_starts_afresh_with_one_line_each(interrupted_sft, stage_argv, references, tmp_path,
                                                                  capsys, monkeypatch):
    run = tmp_path / "run"
    shutil.copytree(interrupted_sft, run)
    monkeypatch.chdir(tmp_path)
    _truncate(run / "checkpoints" / "step-0000006" / "model.safetensors")
    _flip(run / "checkpoints" / "step-0000005" / "random_states_0.pkl")
    capsys.readouterr()
    assert main([*stage_argv["sft"], "--output_dir", "run", "--resume"]) == 0
    warnings = _warnings(capsys.readouterr().err)
    assert len(warnings) == 2 and all(w.endswith("starting from scratch") for w in warnings), warnings
    assert json.loads((run / "summary.json").read_text())["resumed_from"] is None
    assert_same_run(compare_runs(references("sft").run, run, ["."], ["."]))


def test_control_damaged_latest_checkpoint_uses_the_previous(stage_argv, references, tmp_path, monkeypatch, capsys):
    import rl_core.control.run as run_mod

    run = tmp_path / "run"
    argv = [*stage_argv["control"], "--output_dir", str(run)]

    def killed(*a, **k):
        raise RuntimeError("killed")

    monkeypatch.setattr(run_mod, "make_summary", killed)  # dies after its final checkpoint
    with pytest.raises(RuntimeError, match="killed"):
        main(argv)
    monkeypatch.undo()
    found = sorted((run / "checkpoints").glob("step-*"))
    assert len(found) == 2
    _truncate(found[-1] / "state.pt")
    capsys.readouterr()
    assert main([*argv, "--resume"]) == 0
    warnings = _warnings(capsys.readouterr().err)
    assert len(warnings) == 1 and found[-1].name in warnings[0] and f"resuming from {found[0].name}" in warnings[0]
    assert_same_run(compare_runs(references("control").run, run, ["checkpoint.pt"], ["."]))
