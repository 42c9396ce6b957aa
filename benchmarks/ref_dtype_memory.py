"""Peak resident memory of `rlhf dpo` and `rlhf ppo` with the frozen models in fp32 vs bf16 (``--ref_dtype``).

A random-init Llama (hidden 512, 8 layers, 8 heads, intermediate 1376; the sentiment task's word tokenizer) is
the policy, the reference (its frozen copy) and, converted to a sequence classifier, PPO's reward model. Each
run is a fresh ``rlhf`` process; its peak RSS is the kernel's ``ru_maxrss`` for that child (``os.wait4``).
DPO runs with ``--precompute_ref false`` (the reference stays in memory, the case ``--ref_dtype`` is for) and
with the default precompute (the reference is freed before training); PPO with a value-head critic, so the
frozen models are the reference and the reward model.

    .venv/bin/python benchmarks/ref_dtype_memory.py            # ~2 minutes on 2 CPU cores
"""

from __future__ import annotations

import argparse
import json
import os
import random
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHAPE = dict(hidden_size=512, num_layers=8, num_heads=8, intermediate_size=1376, max_position_embeddings=256)


def prepare(work: Path) -> dict[str, str]:
    """The policy (a causal LM directory), a reward model made from it, pairs and prompts."""
    sys.path.insert(0, str(ROOT))
    from rlhf.models import build_tiny_lm, count_parameters, load_reward_model, save_model
    from rlhf.tasks.sentiment import build_tokenizer, sample_review

    tok = build_tokenizer()
    model = build_tiny_lm(tok, "llama", seed=0, **SHAPE)
    save_model(model, tok, work / "model")
    save_model(load_reward_model(str(work / "model"), tok), tok, work / "reward")
    rng = random.Random(0)
    reviews = [sample_review(rng) for _ in range(400)]

    def response() -> str:  # three reviews' completions: ~60 tokens
        return " " + " ".join(c for _, c in rng.sample(reviews, 3))

    prompts = [p for p, _ in reviews[:64]]
    (work / "pairs.jsonl").write_text("".join(json.dumps({"prompt": p, "chosen": response(), "rejected": response()})
                                              + "\n" for p in prompts))
    (work / "prompts.jsonl").write_text("".join(json.dumps({"prompt": p}) + "\n" for p in prompts))
    print(f"model: random-init Llama {SHAPE}, {count_parameters(model) / 1e6:.1f}M parameters, vocab {len(tok)}",
          flush=True)
    return {k: str(work / v) for k, v in
            {"model": "model", "reward": "reward", "pairs": "pairs.jsonl", "prompts": "prompts.jsonl"}.items()}


def run(argv: list[str], threads: int) -> tuple[float, float]:
    """``(peak RSS MiB, wall s)`` of one ``rlhf`` process."""
    import time

    code = "import sys; from cli.main import main; sys.exit(main(sys.argv[1:]))"
    env = dict(os.environ, HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1", RLHF_THREADS=str(threads))
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-c", code, *argv, "--threads", str(threads)], cwd=ROOT, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    err = proc.stderr.read() if proc.stderr else ""
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"failed: rlhf {' '.join(argv)}\n{err[-2000:]}")
    return usage.ru_maxrss / 1024.0, wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=4)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    steps = ["--max_steps", str(args.steps), "--batch_size", "4", "--tensorboard", "false", "--eval_data", "null"]
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        d = prepare(work)
        cases = {
            "dpo (reference kept: --precompute_ref false)": lambda dt, out: [
                "dpo", "--model", d["model"], "--train_data", d["pairs"], "--output_dir", out, "--max_length", "128",
                "--precompute_ref", "false", "--ref_dtype", dt, *steps],
            "dpo (default: reference precomputed, then freed)": lambda dt, out: [
                "dpo", "--model", d["model"], "--train_data", d["pairs"], "--output_dir", out, "--max_length", "128",
                "--ref_dtype", dt, *steps],
            "ppo (reference + reward model; value-head critic)": lambda dt, out: [
                "ppo", "--model", d["model"], "--reward_model", d["reward"], "--train_prompts", d["prompts"],
                "--output_dir", out,
                "--test_prompts", "null", "--critic", "value_head", "--max_new_tokens", "32", "--minibatch_size", "4",
                "--ppo_epochs", "1", "--ref_dtype", dt, *[s for s in steps if s not in ("--eval_data", "null")]],
        }
        rows = []
        for name, argv in cases.items():
            got = {}
            for dt in ("fp32", "bf16"):
                got[dt] = run(argv(dt, str(work / f"out-{len(rows)}-{dt}")), args.threads)
                print(f"{name:52s} ref_dtype {dt}: peak RSS {got[dt][0]:7.0f} MiB  ({got[dt][1]:.1f} s)", flush=True)
            rows.append((name, got))
    print("\n| run | peak RSS fp32 MiB | peak RSS bf16 MiB | saved MiB | wall fp32 / bf16 s |\n|---|---|---|---|---|")
    for name, got in rows:
        (m32, w32), (m16, w16) = got["fp32"], got["bf16"]
        print(f"| {name} | {m32:.0f} | {m16:.0f} | {m32 - m16:.0f} | {w32:.1f} / {w16:.1f} |")


if __name__ == "__main__":
    main()
