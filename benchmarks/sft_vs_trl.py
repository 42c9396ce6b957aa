"""Benchmark (not a test): SFT tokens/second, `rlhf sft` at its defaults against TRL's SFTTrainer in each of its
speed configurations, in one run.

    .venv/bin/python benchmarks/sft_vs_trl.py                                   # demo model, 100 steps, 3 repeats
    .venv/bin/python benchmarks/sft_vs_trl.py --shape 135m --steps 6 --batch_size 8 --repeats 2

Same model directory (``--shape demo``: the demo's SFT model, a 1.1M-parameter Llama; ``--shape 135m``: a
random-init Llama of SmolLM2-135M's shape), the same prompt/completion rows (the demo task's SFT
demonstrations), batch size, max length, optimizer (AdamW, constant lr, grad clipping 1.0), fp32,
completion-only loss, one process, ``--threads`` torch threads. TRL gets the completions with a leading space
because it tokenises ``prompt + completion`` as one string (we tokenise the two separately); the token
sequences are then identical, which the worker checks before timing.

Contenders (each in a FRESH subprocess, interleaved, ``--repeats`` times; the table shows medians):

* ``rlhf`` -- :func:`rlhf.commands.sft.train_sft` at its defaults (length-grouped batches);
* ``rlhf (HF forward)`` -- the same with ``fast_forward: off`` (transformers' own forward, not the lean one);
* ``trl`` -- ``SFTTrainer`` at its defaults (random batches, padded);
* ``trl (group_by_length)`` -- ``train_sampling_strategy="group_by_length"``;
* ``trl (packing)`` -- ``packing=True`` (best-fit-decreasing packing into ``max_length`` rows, padding-free);
* ``trl (padding_free)`` -- ``padding_free=True`` (each batch flattened into one row with position ids);
* ``trl (packing at our tokens per step)`` -- ``packing=True`` with as many packed rows per step as hold the tokens of
  ``--batch_size`` examples (``round(batch_size x mean example length / max_length)``).

Packing at the same ``--batch_size`` counts ROWS, and a ``max_length`` row holds several examples, so each step
trains on several times the tokens (3.9x on the demo's data): a larger batch, not the same work. The
same-tokens-per-step variant is the one that does our work; the headline ratio ``ratio_vs_peer_fastest`` is
taken over the contenders that do the same work, and ``ratio_vs_peer_fastest_any`` over all of them.

``tokens/s`` counts non-padding tokens through the training loop over the loop's wall time as each library
measures it: TRL's ``train_runtime`` (data loading, forward/backward/step, logging, callbacks) and our summary's
``loop_time_s`` (the same span). Model loading and tokenisation are outside both. TRL's loop also computes
per-step entropy and token accuracy for its logs; that is part of what it costs. MFU is ``6 x parameters x
tokens/s`` over the measured fp32 matmul peak (``benchmarks/matmul_peak.py``, same thread count).

Writes ``--out`` (default ``benchmarks/results/sft_vs_trl[_135m].json``) with ``ratio_vs_peer_default``
(rlhf / trl) and ``ratio_vs_peer_fastest`` (rlhf / the fastest TRL configuration) at the top level.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _pairs import (  # noqa: E402
    run_worker,
    announce,
    DEMO,
    add_model_arguments,
    bench_env,
    count_params,
    headline,
    medians,
    peak_flops,
    resolve_model,
    run_contenders,
    write_record,
)

ROOT = Path(__file__).resolve().parents[1]
TRL = ["trl", "trl (group_by_length)", "trl (packing)", "trl (padding_free)", "trl (packing at our tokens per step)",
       "trl (bf16)", "trl (bf16 + group_by_length)", "trl (bf16 + padding_free)", "trl (bf16 + eager)",
       "trl (bf16 + eager + group_by_length)"]
BIGGER_BATCH = {"trl (packing)"}  # more tokens per optimizer step than ours: not the same work
# "rlhf (HF forward)": our loop on transformers' forward. The "(bf16)" contenders train under bf16 autocast,
# which is TRL's own default (SFTConfig.bf16 is True unless fp16 is set, on CPU too); the others are fp32 like ours.
# On a CPU with AMX bf16's matrix products are several times faster (benchmarks/README.md). "+ eager": the model
# with transformers' eager attention instead of its default SDPA, whose bf16 backward is slow on CPU (at the 135M
# shape the faster of TRL's bf16 settings).
CONTENDERS = ["rlhf", "rlhf (HF forward)", "rlhf (bf16)", *TRL]


def _sft_rows(work: Path, n_rows: int) -> str:
    """The demo task's SFT demonstrations, else a freshly written task with ``n_rows`` of them."""
    sys.path.insert(0, str(ROOT))
    if (DEMO / "task" / "sft_train.jsonl").is_file():
        return str(DEMO / "task" / "sft_train.jsonl")
    from rlhf.tasks.sentiment import write_task

    task = write_task(work / "task", seed=0, n_corpus=20, n_sft_train=n_rows, n_sft_test=10, n_rl_train=1, n_rl_test=1)
    return task["sft_train"]


def _worker(args: argparse.Namespace) -> dict:
    import torch

    torch.set_num_threads(args.threads)
    sys.path.insert(0, str(ROOT))
    name = args.worker
    rows = [json.loads(line) for line in Path(args.data_file).read_text().splitlines()]
    work = tempfile.mkdtemp(prefix="sft_bench_")
    if name.startswith("rlhf"):
        from rlhf.commands.sft import SFTConfig, train_sft

        cfg = SFTConfig(output_dir=str(Path(work) / "rlhf"), model=args.model_dir, train_data=args.data_file,
                        eval_data=None, batch_size=args.batch_size, max_length=args.max_length, max_steps=args.steps,
                        lr=1e-3, lr_scheduler="constant", warmup_ratio=0.0, max_grad_norm=1.0, weight_decay=0.0,
                        log_every=args.log_every, save_every=0, tensorboard=False, seed=0,
                        fast_forward="off" if name == "rlhf (HF forward)" else "auto",
                        precision="bf16" if "bf16" in name else "fp32")
        s = train_sft(cfg)
        return {"tokens": s["train_tokens"], "seconds": s["loop_time_s"], "loss": s["train_loss"],
                "tokens_per_s": s["train_tokens"] / s["loop_time_s"]}
    import datasets
    import transformers
    from transformers import AutoModelForCausalLM, AutoTokenizer
    from trl import SFTConfig, SFTTrainer

    from rlhf.data import build_lm_dataset

    transformers.logging.set_verbosity_error()
    tok = AutoTokenizer.from_pretrained(args.model_dir)
    model = AutoModelForCausalLM.from_pretrained(args.model_dir,
                                                 **({"attn_implementation": "eager"} if "eager" in name else {}))
    ds = datasets.Dataset.from_list([{"prompt": r["prompt"], "completion": " " + r["completion"]} for r in rows])
    variant = {"trl": {}, "trl (group_by_length)": {"train_sampling_strategy": "group_by_length"},
               "trl (packing)": {"packing": True}, "trl (padding_free)": {"padding_free": True},
               "trl (packing at our tokens per step)": {"packing": True}, "trl (bf16)": {},
               "trl (bf16 + group_by_length)": {"train_sampling_strategy": "group_by_length"},
               "trl (bf16 + padding_free)": {"padding_free": True}, "trl (bf16 + eager)": {},
               "trl (bf16 + eager + group_by_length)": {"train_sampling_strategy": "group_by_length"}}[name]
    rows_per_step = args.batch_size
    if name == "trl (packing at our tokens per step)":
        ours, _ = build_lm_dataset(args.data_file, tok, max_length=args.max_length)
        mean_len = sum(len(ex["input_ids"]) for ex in ours) / len(ours)
        rows_per_step = max(1, round(args.batch_size * mean_len / args.max_length))
    cfg = SFTConfig(output_dir=str(Path(work) / "trl"), per_device_train_batch_size=rows_per_step,
                    max_steps=args.steps, learning_rate=1e-3, lr_scheduler_type="constant", max_grad_norm=1.0,
                    weight_decay=0.0, warmup_steps=0, logging_steps=args.log_every, save_strategy="no",
                    report_to="none", max_length=args.max_length, completion_only_loss=True, use_cpu=True,
                    bf16="bf16" in name, fp16=False, dataloader_num_workers=0, seed=0, disable_tqdm=True,
                    include_num_input_tokens_seen="non_padding", **variant)
    trainer = SFTTrainer(model=model, args=cfg, train_dataset=ds, processing_class=tok)
    if not variant.get("packing"):
        # Same token sequences and loss masks as ours (checked on the first rows; packed rows differ by design).
        ours, _ = build_lm_dataset(args.data_file, tok, max_length=args.max_length)
        for i in range(8):
            ex = trainer.train_dataset[i]
            assert list(ex["input_ids"]) == ours[i]["input_ids"], (ex["input_ids"], ours[i]["input_ids"])
            mask = ex["completion_mask"] if "completion_mask" in ex else [int(t != -100) for t in ex["labels"]]
            assert list(mask) == ours[i]["response_mask"]
    result = trainer.train()
    losses = [h["loss"] for h in trainer.state.log_history if "loss" in h]
    tokens = float(trainer.state.num_input_tokens_seen)
    seconds = result.metrics["train_runtime"]
    return {"tokens": tokens, "seconds": seconds, "loss": losses[-1] if losses else None,
            "tokens_per_s": tokens / seconds, "rows_per_step": rows_per_step}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_model_arguments(ap)
    ap.add_argument("--data", default="", help="prompt/completion jsonl (default: the demo task's SFT rows)")
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--batch_size", type=int, default=32)
    ap.add_argument("--max_length", type=int, default=64)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--log_every", type=int, default=10)
    ap.add_argument("--contenders", default=",".join(CONTENDERS), help="comma-separated subset of " + ", ".join(CONTENDERS))
    ap.add_argument("--out", default="", help="JSON record (default benchmarks/results/sft_vs_trl[_135m].json)")
    ap.add_argument("--worker", choices=CONTENDERS, help=argparse.SUPPRESS)
    ap.add_argument("--model_dir", help=argparse.SUPPRESS)
    ap.add_argument("--data_file", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        print("RESULT " + json.dumps(run_worker(_worker, args)), flush=True)
        return
    contenders = [c.strip() for c in args.contenders.split(",") if c.strip()]
    if "rlhf" not in contenders or "trl" not in contenders or set(contenders) - set(CONTENDERS):
        sys.exit(f"--contenders: a subset of {CONTENDERS} that includes rlhf and trl")
    out = args.out or str(ROOT / "benchmarks" / "results" / f"sft_vs_trl{'_135m' if args.shape == '135m' else ''}.json")
    with tempfile.TemporaryDirectory(prefix="sft_bench_") as tmp:
        model = resolve_model(args, Path(tmp))
        data = args.data or _sft_rows(Path(tmp), max(4000, args.steps * args.batch_size))
        params = count_params(model)
        peak = peak_flops(args.threads)
        announce(model, params, peak, args, "examples")
        runs = run_contenders(__file__, contenders, args, ("steps", "batch_size", "max_length", "threads", "log_every"),
                              model, data, bench_env(), lambda r: f"{r['tokens_per_s']:9.0f} tokens/s  "
                              f"({r['tokens']:.0f} tokens in {r['seconds']:.2f} s, loss {r['loss']})")
    med = medians(runs, ("tokens", "seconds", "tokens_per_s", "loss"))
    for m in med.values():
        m["mfu"] = 6.0 * params * m["tokens_per_s"] / peak
    heads = headline(med, "tokens_per_s", "rlhf", "trl", [c for c in TRL if c not in BIGGER_BATCH])
    any_heads = headline(med, "tokens_per_s", "rlhf", "trl", TRL)
    heads.update(ratio_vs_peer_fastest_any=any_heads["ratio_vs_peer_fastest"], peer_fastest_any=any_heads["peer_fastest"])
    print(f"\n| contender | tokens | loop s | tokens/s | vs rlhf | MFU | last logged loss |\n|---|---:|---:|---:|---:|---:|---:|")
    for c, m in med.items():
        print(f"| {c} | {m['tokens']:,.0f} | {m['seconds']:.2f} | {m['tokens_per_s']:,.0f} | "
              f"{med['rlhf']['tokens_per_s'] / m['tokens_per_s']:.2f}x | {m['mfu']:.1%} | "
              f"{'-' if m.get('loss') is None else format(m['loss'], '.3f')} |")
    print(f"\nratio rlhf / trl (defaults): {heads['ratio_vs_peer_default']:.2f}x; rlhf / {heads['peer_fastest']} "
          f"(TRL's fastest on the same work): {heads['ratio_vs_peer_fastest']:.2f}x; rlhf / {heads['peer_fastest_any']} "
          f"(fastest of all, larger batches included): {heads['ratio_vs_peer_fastest_any']:.2f}x; "
          f"load {os.getloadavg()[0]:.1f}")
    write_record(out, {**heads, "stage": "sft", "model": model, "shape": args.shape, "parameters": params,
                       "peak_flops": peak, "settings": {k: v for k, v in vars(args).items()
                                                         if k not in ("worker", "model_dir", "data_file")},
                       "median": med, "runs": runs})


if __name__ == "__main__":
    main()
