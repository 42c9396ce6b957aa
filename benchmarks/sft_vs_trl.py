"""Benchmark (not a test): SFT tokens/second, `rlhf sft` against TRL's SFTTrainer, in one run.

    .venv/bin/python benchmarks/sft_vs_trl.py                         # 100 steps, batch 32, max_length 64, 2 threads
    .venv/bin/python benchmarks/sft_vs_trl.py --steps 200 --repeats 3 --threads 2

Same everything: the same tiny Llama (the sentiment base architecture: 4 layers, width 128, random init, saved
once to a directory both load), the same prompt/completion rows (the task's SFT demonstrations), batch size,
max length, optimizer (AdamW, constant lr, grad clipping 1.0), fp32, completion-only loss, one process. TRL gets
the completions with a leading space because it tokenises ``prompt + completion`` as one string (we tokenise
the two separately); the token sequences are then identical, which the script checks before timing.

Each contender runs in a FRESH subprocess (no shared warm-up or allocator state), interleaved, ``--repeats``
times; the table shows the median. ``tokens/s`` counts non-padding tokens through the training loop over the
loop's wall time as each library measures it: TRL's ``train_runtime`` (the ``Trainer.train`` loop: data loading,
forward/backward/step, logging, callbacks) and our summary's ``loop_time_s`` (the same span: data loading,
forward/backward/step, logging). Model loading and tokenisation are outside both.
TRL's loop also computes per-step entropy and token accuracy for its logs; that is part of what it costs.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CONTENDERS = ["rlhf", "trl"]


def _prepare(work: Path, n_rows: int) -> tuple[str, str]:
    """A saved random tiny Llama and a prompt/completion file of ``n_rows`` task demonstrations."""
    sys.path.insert(0, str(ROOT))
    from rlhf.models import build_tiny_lm, save_model
    from rlhf.tasks.sentiment import build_tokenizer, write_task

    task = write_task(work / "task", seed=0, n_corpus=20, n_sft_train=n_rows, n_sft_test=10, n_rl_train=1, n_rl_test=1)
    tok = build_tokenizer()
    model = build_tiny_lm(tok, "llama", hidden_size=128, num_layers=4, num_heads=4, intermediate_size=512,
                          max_position_embeddings=128, seed=0)
    save_model(model, tok, work / "model")
    return str(work / "model"), task["sft_train"]


def _worker(name: str, args: argparse.Namespace) -> dict:
    import torch

    torch.set_num_threads(args.threads)
    sys.path.insert(0, str(ROOT))
    rows = [json.loads(line) for line in Path(args.data).read_text().splitlines()]
    if name == "rlhf":
        from rlhf.commands.sft import SFTConfig, train_sft

        out = Path(args.work) / f"rlhf-{os.getpid()}"
        cfg = SFTConfig(output_dir=str(out), model=args.model, train_data=args.data, eval_data=None,
                        batch_size=args.batch_size, max_length=args.max_length, max_steps=args.steps, lr=1e-3,
                        lr_scheduler="constant", max_grad_norm=1.0, log_every=args.log_every, save_every=0,
                        tensorboard=False, seed=0, group_by_length=args.group_by_length)
        s = train_sft(cfg)
        return {"tokens": s["train_tokens"], "seconds": s["loop_time_s"], "loss": s["train_loss"]}
    # ---- TRL
    import datasets
    from transformers import AutoModelForCausalLM, AutoTokenizer
    from trl import SFTConfig, SFTTrainer

    from rlhf.data import build_lm_dataset

    tok = AutoTokenizer.from_pretrained(args.model)
    model = AutoModelForCausalLM.from_pretrained(args.model)
    ds = datasets.Dataset.from_list([{"prompt": r["prompt"], "completion": " " + r["completion"]} for r in rows])
    cfg = SFTConfig(output_dir=str(Path(args.work) / f"trl-{os.getpid()}"), per_device_train_batch_size=args.batch_size,
                    max_steps=args.steps, learning_rate=1e-3, lr_scheduler_type="constant", max_grad_norm=1.0,
                    weight_decay=0.0, warmup_steps=0, logging_steps=args.log_every, save_strategy="no",
                    report_to="none", max_length=args.max_length, completion_only_loss=True, packing=False,
                    use_cpu=True, bf16=False, fp16=False, dataloader_num_workers=0, seed=0, disable_tqdm=True,
                    include_num_input_tokens_seen="non_padding",
                    train_sampling_strategy="group_by_length" if args.group_by_length else "random")
    trainer = SFTTrainer(model=model, args=cfg, train_dataset=ds, processing_class=tok)
    # Same token sequences and loss masks as ours (checked on the first rows).
    ours, _ = build_lm_dataset(args.data, tok, max_length=args.max_length)
    for i in range(8):
        ex = trainer.train_dataset[i]
        assert list(ex["input_ids"]) == ours[i]["input_ids"], (ex["input_ids"], ours[i]["input_ids"])
        assert [int(t != -100) for t in ex["labels"]] == ours[i]["response_mask"]
    result = trainer.train()
    losses = [h["loss"] for h in trainer.state.log_history if "loss" in h]
    return {"tokens": float(trainer.state.num_input_tokens_seen), "seconds": result.metrics["train_runtime"],
            "loss": losses[-1] if losses else None}


def _median_or_dash(xs: list) -> str:
    xs = [x for x in xs if x is not None]
    return f"{statistics.median(xs):.3f}" if xs else "-"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--batch_size", type=int, default=32)
    ap.add_argument("--max_length", type=int, default=64)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--log_every", type=int, default=10)
    ap.add_argument("--group_by_length", action="store_true",
                    help="length-grouped batches on both sides (our group_by_length, TRL's train_sampling_strategy)")
    ap.add_argument("--worker", choices=CONTENDERS)
    ap.add_argument("--model")
    ap.add_argument("--data")
    ap.add_argument("--work")
    args = ap.parse_args()
    if args.worker:
        print("RESULT " + json.dumps(_worker(args.worker, args)), flush=True)
        return
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1", "TOKENIZERS_PARALLELISM": "false",
           "TQDM_DISABLE": "1"}
    with tempfile.TemporaryDirectory(prefix="sft_bench_") as tmp:
        work = Path(tmp)
        model, data = _prepare(work, n_rows=max(4000, args.steps * args.batch_size))
        results: dict[str, list[dict]] = {c: [] for c in CONTENDERS}
        for _ in range(args.repeats):
            for name in CONTENDERS:
                cmd = [sys.executable, __file__, "--worker", name, "--model", model, "--data", data, "--work", tmp,
                       "--steps", str(args.steps), "--batch_size", str(args.batch_size), "--max_length",
                       str(args.max_length), "--threads", str(args.threads), "--log_every", str(args.log_every)]
                cmd += ["--group_by_length"] if args.group_by_length else []
                proc = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=ROOT)
                line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
                if proc.returncode or not line:
                    sys.exit(f"{name} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
                results[name].append(json.loads(line[0][len("RESULT "):]))
    print(f"\nSFT, tiny Llama (4x128), batch {args.batch_size}, max_length {args.max_length}, {args.steps} steps, "
          f"{args.threads} threads, {'length-grouped' if args.group_by_length else 'random'} batches, "
          f"median of {args.repeats}\n")
    print("| implementation | tokens | loop seconds | tokens/s | last logged loss |")
    print("|---|---:|---:|---:|---:|")
    rate = {}
    for name in CONTENDERS:
        rs = results[name]
        rate[name] = statistics.median(r["tokens"] / r["seconds"] for r in rs)
        print(f"| {name} | {statistics.median(r['tokens'] for r in rs):,.0f} | "
              f"{statistics.median(r['seconds'] for r in rs):.2f} | {rate[name]:,.0f} | "
              f"{_median_or_dash([r['loss'] for r in rs])} |")
    print(f"\nratio rlhf / trl tokens/s: {rate['rlhf'] / rate['trl']:.2f}x")


if __name__ == "__main__":
    main()
