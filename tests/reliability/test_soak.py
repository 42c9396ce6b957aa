"""The kill-and-resume soak (tests/reliability/soak.py), a few cases in CI: random SIGKILLs, SIGKILLs inside a
checkpoint save, a disk that fills up; each resumed run equals the uninterrupted one bitwise and leaves no
temporary file. ``python tests/reliability/soak.py --kills 50`` runs the full soak."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from tests.reliability import harness, soak
from tests.reliability.test_kill_resume import PLANS

KILLS = int(os.environ.get("RLHF_SOAK_KILLS", "6"))
SEED = int(os.environ.get("RLHF_SOAK_SEED", "0"))
KINDS = tuple(os.environ.get("RLHF_SOAK_KINDS", ",".join(soak.KINDS)).split(","))
STAGES = tuple(os.environ.get("RLHF_SOAK_STAGES", ",".join(soak.STAGES)).split(","))


@pytest.fixture(scope="module")
def soak_refs(stage_argv, tmp_path_factory):
    """Each stage's uninterrupted run (with the soak's patches, inactive): its dir, seconds, bytes, checkpoints."""
    harness.start_warm()
    refs = {}
    for stage in STAGES:
        root = tmp_path_factory.mktemp(f"soak_ref_{stage}")
        (root / soak.FAULT_FILE).write_text("{}")
        run = root / "run"
        out, seen = harness.run_cli([*stage_argv[stage], "--output_dir", str(run)], cwd=root, log=root / "ref.log",
                                    patches=soak.PATCHES, watch=lambda: harness.latest_step(run / "checkpoints"))
        assert out.exitcode == 0, out.log[-3000:]
        steps = sorted({s for _, s in seen if s >= 0})
        refs[stage] = {"run": run, "seconds": out.seconds, "bytes": soak.du(run), "ckpt_steps": steps}
    return refs


def test_soak(stage_argv, soak_refs, tmp_path):
    results = []
    for case in soak.plan(KILLS, SEED, KINDS, STAGES):
        stage = case["stage"]
        r = soak.run_case(case, list(stage_argv[stage]), soak_refs[stage], tmp_path / f"case{case['i']}",
                          PLANS[stage].finals)
        results.append(r)
        print(f"[soak] {json.dumps(r, default=str)}", flush=True)
    report = os.environ.get("RLHF_SOAK_REPORT")
    if report:
        Path(report).write_text(json.dumps(results, indent=1, default=str))
    print("\n" + soak.table(results))
    bad = [r for r in results if not soak.ok(r)]
    assert not bad, json.dumps(bad, indent=1, default=str)[-6000:]
