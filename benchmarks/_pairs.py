"""What the pair-based benchmarks (dpo_vs_trl, reward_vs_trl) share: the model and pair file, and the contender loop."""

from __future__ import annotations

import argparse
import json
import random
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def prepare_model_and_pairs(args: argparse.Namespace, work: Path, *, space_prefix: bool = False) -> tuple[str, str]:
    """The model directory and a pair file of exactly ``args.steps * args.batch_size`` pairs.

    The model: ``args.model``, else the sentiment task's SFT model if it has been trained, else a freshly built
    tiny model of the pretrain stage's default size (throughput does not depend on the weights). The pairs:
    ``args.data``, else the task's preference pairs, topped up with pairs synthesised from the task's grammar
    (the more positive completion chosen). ``space_prefix``: start every response with a space, because TRL's
    DPO concatenates prompt and response as strings.
    """
    sys.path.insert(0, str(ROOT))
    from rlhf.models import build_tiny_lm, save_model
    from rlhf.tasks.sentiment import build_tokenizer, gold_score, sample_review

    n = args.steps * args.batch_size
    model = args.model
    if not model:
        sft = ROOT / "runs" / "sentiment" / "sft"
        if (sft / "config.json").is_file():
            model = str(sft)
        else:
            tok = build_tokenizer()
            save_model(build_tiny_lm(tok, seed=0), tok, work / "model")
            model = str(work / "model")
    rows = []
    source = Path(args.data or ROOT / "runs" / "sentiment" / "preferences" / "train.jsonl")
    if source.is_file():
        rows = [json.loads(line) for line in source.read_text().splitlines() if line.strip()]
    rng = random.Random(0)
    while len(rows) < n:
        prompt, a = sample_review(rng)
        _, b = sample_review(rng)
        ga, gb = gold_score([a, b])
        if ga != gb and a != b:
            rows.append({"prompt": prompt, "chosen": a if ga > gb else b, "rejected": b if ga > gb else a})
    if space_prefix:
        for r in rows:
            for k in ("chosen", "rejected"):
                if not r[k].startswith(" "):
                    r[k] = " " + r[k]
    data = work / "pairs.jsonl"
    data.write_text("".join(json.dumps({k: r[k] for k in ("prompt", "chosen", "rejected")}) + "\n" for r in rows[:n]))
    return model, str(data)


def run_contenders(script: str, contenders: list[str], args: argparse.Namespace, keys: tuple[str, ...], model: str,
                   data: str, env: dict[str, str], describe: Callable[[dict], str]) -> dict[str, list[dict]]:
    """Run each contender ``args.repeats`` times, each time in a fresh subprocess of ``script --worker NAME``.

    Repeats are interleaved (every contender once, then again), so a busy machine slows all of them alike. The
    worker prints one ``RESULT {json}`` line; ``keys`` are the ``args`` fields passed on to it, ``describe`` turns
    a result into the progress line printed after each run.
    """
    runs: dict[str, list[dict]] = {c: [] for c in contenders}
    for r in range(args.repeats):
        for c in contenders:
            cmd = [sys.executable, script, "--worker", c, "--model_dir", model, "--data_file", data,
                   *sum(([f"--{k}", str(getattr(args, k))] for k in keys), [])]
            proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
            line = next((ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")), None)
            if proc.returncode or line is None:
                sys.exit(f"{c} failed:\n{proc.stderr[-3000:]}")
            res = json.loads(line[len("RESULT "):])
            runs[c].append(res)
            print(f"  repeat {r + 1} {c:22s} {describe(res)}", flush=True)
    return runs
