"""Kill-and-resume soak: many random faults across sft, reward, dpo, ppo and control, each followed by --resume.

Every case runs a stage's tiny CLI run (``conftest.stage_argv``) in a child process and hits it with one fault:

* ``random``: SIGKILL at a random time of the run (anywhere: start-up, a step, an evaluation, a save);
* ``save``:   SIGKILL while a checkpoint is being written (the child's ``torch.save`` pauses after each file
  written into a temporary checkpoint, so that the kill lands inside the save; which save is random);
* ``disk``:   the disk fills up: as root, the run directory is a tmpfs of a random size smaller than the run
  needs (a real ENOSPC, wherever it strikes: a checkpoint, ``optimizer.bin``, the final model, a metrics row);
  otherwise a write into a checkpoint raises ENOSPC after writing part of its file. The run must stop with ONE
  ``error:`` line, no traceback; space is then freed (the tmpfs grows).

then ``--resume`` runs it to the end. Each resumed run must equal the stage's uninterrupted run bitwise (final
weights and metrics rows, harness.compare_runs) and leave no temporary file behind (``.tmp-*``, ``*.tmp``,
``.lock``, ``.overwritten-run*``).

CI runs a few cases (``test_soak.py``); the full soak is a script::

    python tests/reliability/soak.py --kills 50 [--seed 0] [--report soak.json]

which runs ``test_soak.py`` under pytest with ``RLHF_SOAK_KILLS`` set and prints the table of cases.
"""

from __future__ import annotations

import errno
import json
import os
import random
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import torch

REPO = Path(__file__).resolve().parents[2]
STAGES = ("sft", "reward", "dpo", "ppo", "control")
KINDS = ("random", "save", "disk")
SAVE_PAUSE_S = 0.25
FAULT_FILE = "soak_fault.json"  # in the child's working directory: what the patched torch.save does
LEFTOVER_NAMES = (".lock", ".overwritten-run", ".overwritten-run.partial")

_real_torch_save = torch.save


# ----------------------------------------------------------------------------- patches applied in the children
def _in_temporary_checkpoint(f: Any) -> bool:
    s = str(f)
    return "/.tmp-step-" in s or s.endswith(".pt.tmp")


def faulty_torch_save(obj: Any, f: Any, *args: Any, **kwargs: Any) -> Any:
    """``torch.save`` as the soak's fault file says: pause after a checkpoint file (``save``), or fail with
    ENOSPC after writing part of the ``n``-th one (``disk`` without root)."""
    fault = json.loads(Path(FAULT_FILE).read_text()) if Path(FAULT_FILE).exists() else {}
    if _in_temporary_checkpoint(f) and fault.get("kind") == "enospc":
        count = Path(FAULT_FILE + ".count")
        n = int(count.read_text()) + 1 if count.exists() else 1
        count.write_text(str(n))
        if n == fault["at"]:
            Path(f).write_bytes(b"\0" * 64)
            raise OSError(errno.ENOSPC, "No space left on device", str(f))
    result = _real_torch_save(obj, f, *args, **kwargs)
    if _in_temporary_checkpoint(f) and fault.get("kind") == "pause":
        time.sleep(SAVE_PAUSE_S)
    return result


PATCHES = (("torch", "save", "tests.reliability.soak:faulty_torch_save"),)


# ----------------------------------------------------------------------------- the plan
def plan(n: int, seed: int, kinds: tuple[str, ...] = KINDS, stages: tuple[str, ...] = STAGES) -> list[dict[str, Any]]:
    """``n`` cases: stages in turn, kinds in turn (shifted per round, so each stage meets each kind)."""
    rng = random.Random(seed)
    cases = []
    for i in range(n):
        stage = stages[i % len(stages)]
        kind = kinds[(i % len(stages) + i // len(stages)) % len(kinds)]  # round r: stage j meets kind j + r
        cases.append({"i": i, "stage": stage, "kind": kind, "u": rng.random(), "v": rng.random()})
    return cases


def is_root() -> bool:
    return hasattr(os, "geteuid") and os.geteuid() == 0


def _mount_tmpfs(path: Path, size: int) -> bool:
    path.mkdir(parents=True, exist_ok=True)
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={max(size, 4096)}", "tmpfs", str(path)],
                       capture_output=True)
    return r.returncode == 0


def _grow_tmpfs(path: Path) -> None:
    subprocess.run(["mount", "-o", "remount,size=1g", str(path)], check=True, capture_output=True)


def _umount(path: Path) -> None:
    subprocess.run(["umount", "-l", str(path)], capture_output=True)


def du(path: Path) -> int:
    return sum(p.stat().st_size for p in Path(path).rglob("*") if p.is_file())


def leftovers(run: Path) -> list[str]:
    """Temporary files and directories a finished run must not leave behind."""
    return [str(p.relative_to(run)) for p in Path(run).rglob("*")
            if p.name.startswith(".tmp-") or p.name.endswith(".tmp") or p.name in LEFTOVER_NAMES]


def one_error_line(log: str) -> bool:
    lines = [ln for ln in log.strip().splitlines() if ln.strip()]
    return bool(lines) and lines[-1].startswith("error: ") and "Traceback" not in log


# ----------------------------------------------------------------------------- one case
def run_case(case: dict[str, Any], argv: list[str], ref: dict[str, Any], root: Path, finals: list[str]) -> dict:
    """Fault one run as ``case`` says, resume it to the end, compare with the reference."""
    from tests.reliability import harness
    from tests.reliability.conftest import compare_runs

    root.mkdir(parents=True, exist_ok=True)
    kind, stage = case["kind"], case["stage"]
    mount = None
    run = root / "run"
    fault: dict[str, Any] = {}
    result: dict[str, Any] = {**case}
    if kind == "disk" and is_root():
        # a real full disk: a tmpfs smaller than what the run writes (10-90% of the reference's final size)
        mount = root / "disk"
        size = int(ref["bytes"] * (0.1 + 0.8 * case["u"]))
        if _mount_tmpfs(mount, size):
            run = mount / "run"
            result["tmpfs_bytes"] = size
        else:
            mount = None
    if kind == "disk" and mount is None:
        fault = {"kind": "enospc", "at": 1 + int(case["u"] * 2 * len(ref["ckpt_steps"]))}
    if kind == "save":
        fault = {"kind": "pause"}
    (root / FAULT_FILE).write_text(json.dumps(fault))
    args = [*argv, "--output_dir", str(run)]
    try:
        t0 = time.perf_counter()
        if kind == "random":
            delay = ref["seconds"] * (0.05 + 0.75 * case["u"])
            o = harness.run_until(args, cwd=root, log=root / "fault.log", when=lambda: True, delay=delay,
                                  patches=PATCHES)
            result["delay_s"] = round(delay, 3)
        elif kind == "save":
            # kill inside the save that follows the k-th checkpoint of the reference run (k = 0: the first save)
            k = int(case["u"] * len(ref["ckpt_steps"]))
            after = ref["ckpt_steps"][k - 1] if k else -1
            ck = run / "checkpoints"
            o = harness.run_until(args, cwd=root, log=root / "fault.log", patches=PATCHES,
                                  when=lambda: harness.latest_step(ck) >= after and _saving(ck))
            result["after_checkpoint"] = after
        else:
            o = harness.run_cli(args, cwd=root, log=root / "fault.log", patches=PATCHES)[0]
        result.update(fault_exit=o.exitcode, killed=o.killed, fault_s=round(time.perf_counter() - t0, 2))
        if kind == "disk":
            result["disk_full_hit"] = o.exitcode != 0
            result["one_error_line"] = o.exitcode == 0 or one_error_line(o.log)
            result["error"] = o.log.strip().splitlines()[-1][:300] if o.exitcode else ""
            result["leftovers_after_fault"] = leftovers(run) if run.exists() else []
            if mount is not None:
                _grow_tmpfs(mount)
        (root / FAULT_FILE).write_text("{}")
        final = harness.run_cli([*args, "--resume"], cwd=root, log=root / "resume.log", patches=PATCHES)[0]
        result["resume_exit"] = final.exitcode
        if final.exitcode != 0:
            result["resume_log"] = final.log[-1500:]
            return result
        cmp = compare_runs(ref["run"], run, finals, ["."])
        result["bitwise"] = all(w["bitwise"] for w in cmp["weights"].values()) and \
            all(m["equal"] for m in cmp["metrics"].values())
        result["max_weight_diff"] = max(w["max_abs_diff"] for w in cmp["weights"].values())
        result["leftovers"] = leftovers(run)
    finally:
        if mount is not None:
            _umount(mount)
    return result


def _saving(ck: Path) -> bool:
    """A temporary checkpoint with a file in it (engine or control layout)."""
    try:
        names = os.listdir(ck)
    except OSError:
        return False
    for n in names:
        if n.endswith(".pt.tmp"):
            return True
        if n.startswith(".tmp-step-"):
            try:
                if os.listdir(ck / n):
                    return True
            except OSError:
                pass
    return False


def ok(result: dict[str, Any]) -> bool:
    good = result.get("resume_exit") == 0 and result.get("bitwise") and not result.get("leftovers")
    if result["kind"] == "disk":
        good = good and result.get("one_error_line", False) and not result.get("leftovers_after_fault")
    return bool(good)


def table(results: list[dict[str, Any]]) -> str:
    rows = ["| # | stage | fault | what happened | resumed bitwise | leftovers |", "|---|---|---|---|---|---|"]
    for r in results:
        if r["kind"] == "disk":
            what = (f"disk full ({'tmpfs ' + str(r['tmpfs_bytes']) + ' B' if 'tmpfs_bytes' in r else 'injected'}): "
                    + (r.get("error") or "run fit, exit 0"))
        else:
            what = f"SIGKILL ({'landed' if r.get('killed') else 'run ended first'}; exit {r.get('fault_exit')})"
        rows.append(f"| {r['i']} | {r['stage']} | {r['kind']} | {what[:140]} | {r.get('bitwise')} | "
                    f"{len(r.get('leftovers', [])) + len(r.get('leftovers_after_fault', []))} |")
    return "\n".join(rows)


def main() -> int:
    import argparse

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--kills", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--report", default="soak.json", help="where the cases' results go (JSON)")
    p.add_argument("--kinds", default=",".join(KINDS), help="faults to draw from (comma-separated)")
    p.add_argument("--stages", default=",".join(STAGES), help="stages to draw from (comma-separated)")
    a = p.parse_args()
    env = {**os.environ, "RLHF_SOAK_KILLS": str(a.kills), "RLHF_SOAK_SEED": str(a.seed),
           "RLHF_SOAK_KINDS": a.kinds, "RLHF_SOAK_STAGES": a.stages,
           "RLHF_SOAK_REPORT": str(Path(a.report).absolute()), "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1"}
    cmd = [sys.executable, "-m", "pytest", str(REPO / "tests" / "reliability" / "test_soak.py"), "-q", "-x", "-s",
           "-p", "no:cacheprovider"]
    return subprocess.call(cmd, cwd=REPO, env=env)


if __name__ == "__main__":
    sys.exit(main())
