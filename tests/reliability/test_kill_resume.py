"""Kill and resume: every stage, killed with SIGKILL and restarted with ``--resume``, ends with the same final
weights and metrics rows as an uninterrupted run with the same seed -- bitwise, on CPU.

Each stage runs through the CLI in a child process (:mod:`tests.reliability.harness`) on a tiny config that
checkpoints every step (control: every 2 rollouts). The uninterrupted reference run is watched to learn when
each checkpoint appears; the interrupted run is then killed at the planned points, one process per point, each
restarted with ``--resume``:

* ``("checkpoints", k, False)``: right after checkpoint ``k`` appears (the window between a checkpoint and the
  metrics, evaluations and model files that follow it);
* ``("checkpoints", k, True)``: at a random time between checkpoint ``k`` and the next one (mid-step,
  mid-evaluation or mid-save, wherever it lands; the seed of the draw is in the failure message);
* ``("model.safetensors", None, False)``: as soon as that file appears (the final save, after the final
  checkpoint and the final evaluation's metrics row: the row must not be written twice).

and a last ``--resume`` runs it to the end. CI tries two points per stage; ``-m slow`` tries more, including
plain ``python -m cli.main`` subprocesses. The largest differences seen are printed (``-s``) and collected in
``docs/reliability.md``.
"""

from __future__ import annotations

import os
import random
import signal
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.reliability import harness
from tests.reliability.conftest import STAGE_PATCHES, STAGE_WATCH, Reference, assert_same_run, compare_runs

# (checkpoint dir relative to the run dir, step, random delay after it?), or (file, None, False): when it appears
Point = tuple[str, "int | None", bool]


@dataclass
class Plan:
    finals: list[str]  # final models (HF dirs, or a control checkpoint.pt), relative to the run dir
    metrics: list[str]  # directories holding a metrics.jsonl, relative to the run dir
    points: list[Point]  # CI kill points
    slow_points: list[Point]  # more kill points for -m slow


CK, MODEL = "checkpoints", ("model.safetensors", None, False)
PLANS = {
    "sft": Plan(["."], ["."], [(CK, 3, True), MODEL],
                [(CK, 1, True), (CK, 2, False), (CK, 3, True), (CK, 4, False), (CK, 5, True), (CK, 6, False),
                 MODEL]),
    "reward": Plan(["."], ["."], [(CK, 2, False), (CK, 4, True)],
                   [(CK, 1, True), (CK, 3, False), (CK, 4, True), (CK, 5, False), (CK, 6, False), MODEL]),
    "dpo": Plan([".", "models/step-0000006"], ["."], [(CK, 3, False), (CK, 4, True)],
                [(CK, 1, False), (CK, 2, True), (CK, 3, True), (CK, 5, True), (CK, 6, False), MODEL]),
    "ppo": Plan([".", "critic", "models/step-0000002"], ["."], [(CK, 2, False), (CK, 3, True)],
                [(CK, 1, True), (CK, 2, True), (CK, 3, False), (CK, 4, True), (CK, 5, False), MODEL]),
    "control": Plan(["checkpoint.pt"], ["."], [(CK, 256, False), (CK, 768, True)],
                    [(CK, 256, True), (CK, 512, False), (CK, 768, True), (CK, 1024, True), (CK, 1280, False),
                     ("checkpoint.pt", None, False)]),
    "pipeline": Plan(["base", "sft", "reward", "ppo", "dpo"], ["base", "sft", "reward", "ppo", "dpo"],
                     [("sft/checkpoints", 3, False), ("ppo/checkpoints", 1, True)],
                     [("base/checkpoints", 3, True), ("sft/checkpoints", 3, False),
                      ("reward/model.safetensors", None, False), ("ppo/checkpoints", 1, True),
                      ("ppo/checkpoints", 2, False), ("dpo/checkpoints", 1, True)]),
}
RESULTS: dict[str, dict] = {}


def _watch(run: Path, dirs: list[str]):
    return lambda: tuple(harness.latest_step(run / d) for d in dirs)


def kill_and_resume(stage: str, argv: list[str], points: list[Point], root: Path, seed: int, ref: Reference,
                    runner: str = "fork") -> dict:
    """A run killed at ``points`` and resumed after each, compared with the reference run."""
    plan = PLANS[stage]
    patches = STAGE_PATCHES.get(stage, ())
    rng = random.Random(seed)
    dirs = STAGE_WATCH[stage]
    cut = root / "cut"
    kills = []
    for i, (d, step, rand) in enumerate(points):
        delay = rng.uniform(0.0, max(ref.gap_after(d, step), 0.0)) if rand else 0.0
        args = [*argv, "--output_dir", str(cut)] + (["--resume"] if i else [])
        when = harness.checkpoint_reached(cut / d, step) if step is not None else (cut / d).exists
        if runner == "fork":
            o = harness.run_until(args, cwd=root, log=root / f"cut{i}.log", when=when, delay=delay,
                                  state=_watch(cut, dirs), patches=patches)
        else:
            o = harness.subprocess_until(args, cwd=root, when=when, delay=delay, state=_watch(cut, dirs))
        assert o.exitcode in (0, -signal.SIGKILL), o.log[-3000:]
        kills.append({"point": (d, step, rand), "delay_s": round(delay, 3), "killed": o.killed, **o.at})
    final = harness.run_cli([*argv, "--output_dir", str(cut), "--resume"], cwd=root, log=root / "final.log",
                            patches=patches)[0]
    assert final.exitcode == 0, final.log[-3000:]
    return {"kills": kills, **compare_runs(ref.run, cut, plan.finals, plan.metrics)}


def _check(stage: str, result: dict, seed: int) -> None:
    RESULTS.setdefault(stage, {"points": 0, "killed": 0, "max_weight_diff": 0.0, "max_metric_diff": 0.0})
    agg = RESULTS[stage]
    agg["points"] += len(result["kills"])
    agg["killed"] += sum(k["killed"] for k in result["kills"])
    agg["max_weight_diff"] = max([agg["max_weight_diff"], *(w["max_abs_diff"] for w in result["weights"].values())])
    agg["max_metric_diff"] = max([agg["max_metric_diff"], *(m["max_abs_diff"] for m in result["metrics"].values())])
    print(f"\n[kill-resume] {stage} seed={seed}: {result}")
    try:
        assert_same_run(result)
    except AssertionError as e:
        raise AssertionError(f"{stage} (seed {seed}): {e}; kills {result['kills']}") from None
    assert any(k["killed"] for k in result["kills"]), f"{stage}: no kill landed before the run ended: {result}"


@pytest.fixture(scope="module", autouse=True)
def _warm_fork_server():
    harness.start_warm()
    yield
    if RESULTS:
        print("\n[kill-resume] summary:", RESULTS)


@pytest.mark.parametrize("stage", list(PLANS))
def test_kill_and_resume_equals_uninterrupted(stage, stage_argv, references, tmp_path):
    seed = int(os.environ.get("RLHF_KILL_SEED", "0")) + sorted(PLANS).index(stage)
    result = kill_and_resume(stage, stage_argv[stage], PLANS[stage].points, tmp_path, seed, references(stage))
    _check(stage, result, seed)


@pytest.mark.slow
@pytest.mark.parametrize("stage", list(PLANS))
def test_kill_and_resume_more_points(stage, stage_argv, references, tmp_path):
    seed = 100 + int(os.environ.get("RLHF_KILL_SEED", "0")) + sorted(PLANS).index(stage)
    result = kill_and_resume(stage, stage_argv[stage], PLANS[stage].slow_points, tmp_path, seed, references(stage))
    _check(stage, result, seed)


@pytest.mark.slow
@pytest.mark.parametrize("stage", ["sft", "control"])
def test_kill_and_resume_plain_subprocesses(stage, stage_argv, references, tmp_path):
    """The same with ``python -m cli.main`` started afresh for every killed run (no fork server)."""
    seed = 200 + sorted(PLANS).index(stage)
    result = kill_and_resume(stage, stage_argv[stage], PLANS[stage].points, tmp_path, seed, references(stage),
                             runner="subprocess")
    _check(stage, result, seed)
