"""Helpers of the reliability tests: `rlhf` CLI child processes that can be killed, and run comparisons.

Every kill-and-resume test runs the real command line (``cli.main.main(argv)``, exactly what ``python -m
cli.main`` runs) in a child process and kills it with a real signal. Starting Python and importing torch and
transformers costs several seconds per process on the CI machine, so children are forked from a warm
``multiprocessing`` *forkserver*: a separate, freshly executed Python process that imported those modules once
(and ran no torch op, so no thread pool exists to be inherited by a fork). A child is an ordinary OS process
with its own pid, stdout/stderr going to a log file; ``os.kill(pid, SIGKILL)`` kills it as it would kill
``python -m cli.main``. The slow tests additionally use plain ``python -m cli.main`` subprocesses.

Comparisons: final weights are read from the run's safetensors files (for ``rlhf control``, the agent's tensors
in ``checkpoint.pt``); metrics rows from ``metrics.jsonl`` without the wall-clock fields (``time/*``,
``*_per_second``, ``*_s``), which measure the machine rather than the run.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[2]
PYTHON = sys.executable

# Imported once by the fork server, so that a child starts in milliseconds.
PRELOAD = [
    "torch", "numpy", "yaml", "safetensors.torch", "transformers", "accelerate", "datasets", "tokenizers",
    "gymnasium", "transformers.models.llama.modeling_llama", "transformers.trainer_pt_utils",
    "transformers.optimization", "huggingface_hub",
    "cli.main", "cli.config", "rl_core.infra.runs", "rl_core.control.train", "rlhf.engine", "rlhf.data", "rlhf.models",
    "rlhf.sequence", "rlhf.commands.sft", "rlhf.commands.reward", "rlhf.reward_model", "rlhf.commands.preferences", "rlhf.commands.dpo", "rlhf.commands.ppo",
    "rlhf.rollout", "rlhf.commands.generate", "rlhf.commands.evaluate", "rlhf.commands.report", "rlhf.commands.pipeline", "rlhf.tasks.sentiment",
    "rlhf.tasks.config", "tests.reliability.harness",
]
CHILD_ENV = {"HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1", "TOKENIZERS_PARALLELISM": "false",
             "TRANSFORMERS_NO_ADVISORY_WARNINGS": "1", "OMP_NUM_THREADS": "1", "RLHF_THREADS": "1"}
VOLATILE = re.compile(r"(^time/|per_second|_s$|^runtime)")
_CTX: Any = None


# ----------------------------------------------------------------------------- child processes
def context() -> Any:
    """The forkserver context (started on first use, with the heavy modules preloaded)."""
    global _CTX
    if _CTX is None:
        # The fork server is a fresh interpreter: it finds the repository through PYTHONPATH.
        os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH")) if p)
        for k, v in CHILD_ENV.items():
            os.environ.setdefault(k, v)
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(PRELOAD)
        _CTX = ctx
    return _CTX


def _child(argv: list[str], cwd: str, log: str, patches: Sequence[tuple[str, str, str]] = ()) -> None:
    """Child body: stdout and stderr to ``log``, run the CLI, exit with its code (tracebacks exit 1).

    ``patches``: ``(module, attribute, "module:replacement")`` swaps applied first (e.g. the pipeline's
    report, whose figures take longer to draw than the tiny stages take to train, and which is redrawn from
    the run's files on every run anyway)."""
    fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)
    os.chdir(cwd)
    os.environ.update(CHILD_ENV)
    import importlib

    for module, attr, ref in patches:
        mod, name = ref.split(":")
        setattr(importlib.import_module(module), attr, getattr(importlib.import_module(mod), name))
    from cli.main import main

    code = main(list(argv))
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


@dataclass
class Outcome:
    """What became of one child: its exit code (negative: killed by that signal), whether the test killed it,
    the checkpoint steps present when it was killed, and its log."""

    exitcode: int | None
    killed: bool = False
    seconds: float = 0.0
    at: dict[str, Any] = field(default_factory=dict)
    log: str = ""


class Child:
    """One CLI run in a forked child process."""

    def __init__(self, argv: Sequence[str], *, cwd: Path, log: Path, patches: Sequence[tuple[str, str, str]] = ()):
        self.log = Path(log)
        self.log.parent.mkdir(parents=True, exist_ok=True)
        self.t0 = time.perf_counter()
        self.proc = context().Process(target=_child, args=(list(argv), str(cwd), str(self.log), list(patches)),
                                      daemon=True)
        self.proc.start()

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.is_alive()

    def signal(self, sig: int) -> None:
        os.kill(self.proc.pid, sig)

    def wait(self, timeout: float = 300.0) -> Outcome:
        self.proc.join(timeout)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join()
            raise TimeoutError(f"child {self.proc.pid} ran over {timeout}s; log:\n{self.read_log()}")
        return Outcome(self.proc.exitcode, seconds=time.perf_counter() - self.t0, log=self.read_log())

    def read_log(self) -> str:
        return self.log.read_text(errors="replace") if self.log.exists() else ""


def run_cli(argv: Sequence[str], *, cwd: Path, log: Path, timeout: float = 300.0,
            watch: Callable[[], Any] | None = None, patches: Sequence[tuple[str, str, str]] = ()
            ) -> tuple[Outcome, list[tuple[float, Any]]]:
    """Run to completion; ``watch()`` is polled meanwhile and each new value recorded with its time."""
    child = Child(argv, cwd=cwd, log=log, patches=patches)
    seen: list[tuple[float, Any]] = []
    if watch is not None:
        while child.alive():
            value = watch()
            if not seen or seen[-1][1] != value:
                seen.append((time.perf_counter() - child.t0, value))
            time.sleep(0.005)
    return child.wait(timeout), seen


def run_until(argv: Sequence[str], *, cwd: Path, log: Path, when: Callable[[], bool], delay: float = 0.0,
              sig: int = signal.SIGKILL, timeout: float = 300.0, state: Callable[[], Any] | None = None,
              patches: Sequence[tuple[str, str, str]] = ()) -> Outcome:
    """Start a run, wait until ``when()`` holds, sleep ``delay`` seconds, send ``sig``; wait for the exit.

    A run that ends before the condition (or the delay) is simply waited for (``killed`` False).
    """
    child = Child(argv, cwd=cwd, log=log, patches=patches)
    deadline = time.monotonic() + timeout
    while child.alive() and not when():
        if time.monotonic() > deadline:
            break
        time.sleep(0.002)
    if delay and child.alive():
        time.sleep(delay)
    killed = False
    at: dict[str, Any] = {}
    if child.alive():
        at = {"state": state() if state else None, "after_s": round(time.perf_counter() - child.t0, 3)}
        try:
            child.signal(sig)
            killed = True
        except ProcessLookupError:
            pass
    out = child.wait(timeout)
    out.killed, out.at = killed and out.exitcode != 0, at
    return out


def subprocess_until(argv: Sequence[str], *, cwd: Path, when: Callable[[], bool], delay: float = 0.0,
                     sig: int = signal.SIGKILL, timeout: float = 300.0,
                     state: Callable[[], Any] | None = None) -> Outcome:
    """:func:`run_until` with a plain ``python -m cli.main ARGV`` subprocess (a fresh interpreter, no fork
    server): slower to start, and the most literal form of the test."""
    env = {**os.environ, **CHILD_ENV, "PYTHONPATH": str(REPO)}
    log = Path(cwd) / f"subprocess-{time.monotonic_ns()}.log"
    t0 = time.perf_counter()
    with open(log, "w") as f:
        proc = subprocess.Popen([PYTHON, "-m", "cli.main", *argv], cwd=cwd, env=env, stdout=f, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + timeout
        while proc.poll() is None and not when() and time.monotonic() < deadline:
            time.sleep(0.002)
        if delay and proc.poll() is None:
            time.sleep(delay)
        at: dict[str, Any] = {}
        killed = False
        if proc.poll() is None:
            at = {"state": state() if state else None, "after_s": round(time.perf_counter() - t0, 3)}
            proc.send_signal(sig)
            killed = True
        code = proc.wait(timeout)
    return Outcome(code, killed=killed and code != 0, seconds=time.perf_counter() - t0, at=at,
                   log=log.read_text(errors="replace"))


# ----------------------------------------------------------------------------- what a run has written
_STEP = re.compile(r"^step[-_](\d+)(\.pt)?$")


def checkpoint_steps(ckpt_dir: Path) -> list[int]:
    """Steps of the finished checkpoints in a ``checkpoints/`` directory (engine dirs or control .pt files)."""
    try:
        names = os.listdir(ckpt_dir)
    except OSError:
        return []
    return sorted(int(m.group(1)) for m in map(_STEP.match, names) if m)


def latest_step(ckpt_dir: Path) -> int:
    steps = checkpoint_steps(ckpt_dir)
    return steps[-1] if steps else -1


def checkpoint_reached(ckpt_dir: Path, step: int) -> Callable[[], bool]:
    return lambda: latest_step(ckpt_dir) >= step


def tensors(path: Path) -> dict[str, Any]:
    """Every tensor of a run's final model: the safetensors files of an HF directory, or the agent of a
    control ``checkpoint.pt``."""
    import torch
    from safetensors.torch import load_file

    path = Path(path)
    if path.is_file() and path.suffix == ".pt":
        return dict(torch.load(path, map_location="cpu", weights_only=False)["agent"])
    out: dict[str, Any] = {}
    files = sorted(path.glob("*.safetensors"))
    if not files:
        raise AssertionError(f"no safetensors in {path}")
    for f in files:
        out.update(load_file(str(f)))
    return out


def max_abs_diff(a: dict[str, Any], b: dict[str, Any]) -> float:
    """Largest absolute elementwise difference between two tensor dicts (which must share keys and shapes)."""
    assert sorted(a) == sorted(b), (sorted(set(a) ^ set(b)))
    worst = 0.0
    for k in a:
        assert a[k].shape == b[k].shape, k
        if a[k].numel():
            worst = max(worst, float((a[k].double() - b[k].double()).abs().max()))
    return worst


def bitwise_equal(a: dict[str, Any], b: dict[str, Any]) -> bool:
    import torch

    return sorted(a) == sorted(b) and all(torch.equal(a[k], b[k]) for k in a)


def metric_rows(run_dir: Path) -> list[dict[str, Any]]:
    """metrics.jsonl rows without the wall-clock fields."""
    p = Path(run_dir) / "metrics.jsonl"
    rows = [json.loads(line) for line in p.read_text().splitlines() if line.strip()] if p.exists() else []
    return [{k: v for k, v in r.items() if not VOLATILE.search(k)} for r in rows]


def metrics_diff(a: list[dict[str, Any]], b: list[dict[str, Any]]) -> float:
    """Largest difference between two metrics files row by row (inf when rows or keys differ)."""
    if len(a) != len(b):
        return float("inf")
    worst = 0.0
    for ra, rb in zip(a, b):
        if sorted(ra) != sorted(rb):
            return float("inf")
        for k in ra:
            va, vb = ra[k], rb[k]
            if isinstance(va, (int, float)) and isinstance(vb, (int, float)):
                worst = max(worst, abs(float(va) - float(vb)))
            elif va != vb:
                return float("inf")
    return worst


def watch_checkpoints(ckpt_dir: Path) -> Callable[[], int]:
    return lambda: latest_step(ckpt_dir)


def appearance_times(seen: list[tuple[float, Any]]) -> dict[Any, float]:
    """First time each watched value was seen (``run_cli(watch=...)``)."""
    out: dict[Any, float] = {}
    for t, v in seen:
        out.setdefault(v, t)
    return out


def stub_report(root: Any) -> Path:
    """Stands in for :func:`rlhf.commands.report.write_report` in the pipeline kill tests (see :func:`_child`)."""
    path = Path(root) / "report.md"
    path.write_text("# report (not drawn in this test)\n")
    return path


def start_warm() -> None:
    """Start the fork server now (so its import time is not charged to the first timed child)."""
    c = Child(["--help"], cwd=REPO, log=Path(os.devnull))
    c.proc.join(120)
