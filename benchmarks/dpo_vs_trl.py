"""Benchmark (not a test): `rlhf dpo` against TRL's DPOTrainer, same model, pairs, batch size and max length.

    .venv/bin/python benchmarks/dpo_vs_trl.py                       # demo SFT model + demo pairs, 3 repeats
    .venv/bin/python benchmarks/dpo_vs_trl.py --shape 135m --steps 5 --batch_size 8 --repeats 2

Each contender trains for ``--steps`` optimizer steps of ``--batch_size`` pairs (one epoch over exactly
``steps * batch_size`` pairs, so our reference pre-pass covers exactly the pairs trained on) in a FRESH
subprocess, so that its peak resident memory (``resource.getrusage(RUSAGE_SELF).ru_maxrss``, i.e. the process's
maxrss, which counts torch's CPU tensors; tracemalloc would only see Python objects) is its own. The
contenders run interleaved, ``--repeats`` times; the table reports the median.

Contenders:

* ``rlhf`` -- :func:`rlhf.commands.dpo.train_dpo`, defaults: reference log-probs precomputed once, reference freed;
* ``rlhf (live ref)`` -- ``precompute_ref: false`` (the reference model runs on every batch);
* ``rlhf (HF forward)`` -- ``fast_forward: off``: our loop on transformers' own forward (not run by default);
* ``rlhf (no response grouping)`` -- ``group_responses: false`` (not run by default). By default, on pairs whose
  responses recur (the demo's: all 6 pairs of 4 responses per prompt), ours batches the pairs that share
  responses together and runs each distinct response once per batch, and its pre-pass runs each distinct response
  once: its steps then hold about ``--batch_size`` pairs (whole groups), and its pairs/s count the pairs it trained
  on (``train_pairs`` of its summary);
* ``trl`` -- ``trl.DPOTrainer`` with its defaults (``precompute_ref_log_probs=False``: the reference runs on
  every batch), except: fp32 (``bf16=False``), no activation checkpointing (neither side checkpoints), no
  reporting; same lr / schedule / warm-up / grad clipping / seed. It saves what ours saves: its default
  ``save_strategy="steps"`` writes a resumable checkpoint (model, optimiser, scheduler, RNG) at the last step, as
  our run's final checkpoint, and ``trainer.save_model`` writes the final model directory, as our run does;
* ``trl (precompute)`` -- the same with ``precompute_ref_log_probs=True``;
* ``trl (group_by_length)`` -- TRL's defaults plus ``train_sampling_strategy="group_by_length"`` (our default
  batching), fed a ``length`` column (pair width in tokens) and ``remove_unused_columns=False`` so the sampler
  sees it (TRL's DPO datasets have no ``input_ids`` column to measure);
* ``trl (group_by_length + precompute)`` -- both;
* ``trl (padding_free)`` -- ``padding_free=True`` (each batch flattened into one row with position ids).

The headline ratios are on end-to-end pairs/s: ``ratio_vs_peer_default`` (rlhf / trl) and
``ratio_vs_peer_fastest`` (rlhf / the fastest TRL configuration), written at the top level of ``--out``
(default ``benchmarks/results/dpo_vs_trl[_135m].json``) with the loop ratios beside them. MFU is
``6 x parameters x (2 x prompt + chosen + rejected tokens per pair) x loop pairs/s`` over the measured fp32
matmul peak (``benchmarks/matmul_peak.py``): the FLOPs of the plain policy work, whatever a contender skips
(the reference pass is not counted).

``pairs/s`` is end to end: ``steps * batch_size`` over the wall time from the call that loads the model from
its directory to the end of training (tokenisation, the reference pass, the training loop, the final checkpoint
and the final model directory included on both sides; the libraries are imported before the clock starts on
both sides; no evaluation on either side: ``eval_data=None``, no TRL eval set). ``loop pairs/s`` is over the
training loop alone as each library reports it (our summary's ``train_time_s``, which counts
forward/backward/step only; TRL's ``train_runtime``, which also counts its data loading, callbacks, its
precompute pass and its end-of-training checkpoint), so it is indicative only.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _pairs import (  # noqa: E402
    run_worker,
    announce,
    add_model_arguments,
    bench_env,
    count_params,
    headline,
    medians,
    pair_tokens,
    peak_flops,
    prepare_model_and_pairs,
    run_contenders,
    write_record,
)

ROOT = Path(__file__).resolve().parents[1]
TRL = ["trl", "trl (precompute)", "trl (group_by_length)", "trl (group_by_length + precompute)", "trl (padding_free)",
       "trl (bf16)", "trl (bf16 + group_by_length + precompute)", "trl (bf16 + eager + group_by_length + precompute)"]
# The "(bf16)" contenders train under bf16 autocast, which is TRL's own default (DPOConfig.bf16 is True unless
# fp16 is set, on CPU too); the others are fp32 like ours. On a CPU with AMX its matrix products are several
# times faster (benchmarks/README.md).
CONTENDERS = ["rlhf", "rlhf (live ref)", "rlhf (HF forward)", "rlhf (bf16)", "rlhf (no response grouping)", *TRL]
DEFAULT_CONTENDERS = ["rlhf", *TRL]


def _maxrss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


# ----------------------------------------------------------------------------- workers (one per subprocess)
def _worker(args: argparse.Namespace) -> dict:
    import torch

    torch.set_num_threads(args.threads)
    sys.path.insert(0, str(ROOT))
    out = tempfile.mkdtemp(prefix="dpo_bench_")
    n_pairs = args.steps * args.batch_size
    common = dict(lr=args.lr, warmup_ratio=0.1, max_grad_norm=1.0, seed=0)
    if args.worker.startswith("rlhf"):
        # Import what train_dpo imports lazily, so that neither side's wall time counts library imports (the TRL
        # worker imports trl, and with it transformers, accelerate and datasets, before its clock starts).
        import accelerate  # noqa: F401
        import transformers.trainer_pt_utils  # noqa: F401
        from transformers import AutoModelForCausalLM, AutoTokenizer, LlamaForCausalLM  # noqa: F401

        import rlhf.engine  # noqa: F401
        import rlhf.models  # noqa: F401
        import rlhf.pairs  # noqa: F401
        from rlhf.commands.dpo import DPOConfig, train_dpo

        base_rss = _maxrss_mib()
        cfg = DPOConfig(output_dir=out, model=args.model_dir, train_data=args.data_file, eval_data=None,
                        batch_size=args.batch_size, max_steps=args.steps, max_length=args.max_length,
                        beta=args.beta, lr_scheduler="linear", log_every=args.steps, save_every=0,
                        save_models=False, tensorboard=False, precompute_ref=args.worker != "rlhf (live ref)",
                        ref_batch_size=args.batch_size, group_responses=args.worker != "rlhf (no response grouping)",
                        fast_forward="off" if args.worker == "rlhf (HF forward)" else "auto",
                        precision="bf16" if "bf16" in args.worker else "fp32", **common)
        t0 = time.perf_counter()
        summary = train_dpo(cfg)
        wall = time.perf_counter() - t0
        loop = summary["train_time_s"]
        loss = summary["train"].get("train/loss")
        n_pairs = summary["train_pairs"]  # grouped pairs: steps of whole groups, about batch_size pairs each
    else:
        import transformers
        from datasets import load_dataset
        from transformers import AutoTokenizer
        from transformers import LlamaForCausalLM  # noqa: F401  (as on our side)
        from trl import DPOConfig, DPOTrainer

        transformers.logging.set_verbosity_error()
        os.environ["TQDM_DISABLE"] = "1"
        base_rss = _maxrss_mib()
        t0 = time.perf_counter()
        tok = AutoTokenizer.from_pretrained(args.model_dir)
        dataset = load_dataset("json", data_files=args.data_file, split="train")
        grouped = "group_by_length" in args.worker
        if grouped:
            def width(row):
                p = len(tok(row["prompt"], add_special_tokens=False)["input_ids"])
                c = len(tok(row["chosen"], add_special_tokens=False)["input_ids"])
                r = len(tok(row["rejected"], add_special_tokens=False)["input_ids"])
                return {"length": p + max(c, r) + 1}  # + EOS
            dataset = dataset.map(width)
        targs = DPOConfig(output_dir=out, per_device_train_batch_size=args.batch_size, max_steps=args.steps,
                          max_length=args.max_length, beta=args.beta, learning_rate=args.lr,
                          lr_scheduler_type="linear", warmup_steps=common["warmup_ratio"],
                          max_grad_norm=common["max_grad_norm"], seed=0, bf16="bf16" in args.worker,
                          activation_checkpointing=False, use_cpu=True, report_to=[],
                          # its default strategy: one checkpoint, at the last step (as our final checkpoint)
                          save_strategy="steps", save_steps=max(args.steps, 500), logging_steps=args.steps,
                          disable_tqdm=True, dataloader_num_workers=0,
                          precompute_ref_log_probs="precompute" in args.worker,
                          padding_free=args.worker == "trl (padding_free)",
                          precompute_ref_batch_size=args.batch_size,
                          # "+ eager": transformers' eager attention (SDPA's bf16 backward is slow on CPU)
                          **({"model_init_kwargs": {"attn_implementation": "eager"}} if "eager" in args.worker else {}),
                          **({"train_sampling_strategy": "group_by_length", "remove_unused_columns": False}
                             if grouped else {}))
        trainer = DPOTrainer(model=args.model_dir, args=targs, train_dataset=dataset, processing_class=tok)
        result = trainer.train()
        trainer.save_model(out)  # the final model directory, as our run writes its output_dir
        wall = time.perf_counter() - t0
        loop = result.metrics["train_runtime"]
        loss = result.training_loss
    return {"contender": args.worker, "pairs": n_pairs, "wall_s": wall, "loop_s": loop,
            "pairs_per_s": n_pairs / wall, "loop_pairs_per_s": n_pairs / loop, "peak_rss_mib": _maxrss_mib(),
            "rss_after_imports_mib": base_rss, "final_loss": loss}


# ----------------------------------------------------------------------------- driver
def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_model_arguments(p)
    p.add_argument("--data", default="", help="preference jsonl (default: runs/demo/prefs/train.jsonl, else pairs "
                   "sampled from the task grammar)")
    p.add_argument("--steps", type=int, default=40)
    p.add_argument("--batch_size", type=int, default=32)
    p.add_argument("--max_length", type=int, default=96)
    p.add_argument("--beta", type=float, default=0.1)
    p.add_argument("--lr", type=float, default=5e-5)
    p.add_argument("--threads", type=int, default=1, help="torch threads per contender (1: robust on a shared machine)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--contenders", default=",".join(DEFAULT_CONTENDERS),
                   help="comma-separated subset of " + ", ".join(CONTENDERS))
    p.add_argument("--out", default="", help="JSON record (default benchmarks/results/dpo_vs_trl[_135m].json)")
    p.add_argument("--worker", default="", help=argparse.SUPPRESS)
    p.add_argument("--model_dir", default="", help=argparse.SUPPRESS)
    p.add_argument("--data_file", default="", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.worker:
        print("RESULT " + json.dumps(run_worker(_worker, args)), flush=True)
        return

    contenders = [c.strip() for c in args.contenders.split(",") if c.strip()]
    unknown = [c for c in contenders if c not in CONTENDERS] + [c for c in ("rlhf", "trl") if c not in contenders]
    if unknown:
        sys.exit(f"--contenders: unknown or missing (rlhf and trl are required): {unknown}")
    out = args.out or str(ROOT / "benchmarks" / "results" / f"dpo_vs_trl{'_135m' if args.shape == '135m' else ''}.json")
    with tempfile.TemporaryDirectory(prefix="dpo_bench_data_") as tmp:
        model, data = prepare_model_and_pairs(args, Path(tmp), space_prefix=True)
        params, peak = count_params(model), peak_flops(args.threads)
        tokens_per_pair = pair_tokens(model, data, args.max_length)
        announce(model, params, peak, args, "pairs")
        runs = run_contenders(__file__, contenders, args, ("steps", "batch_size", "max_length", "beta", "lr", "threads"),
                              model, data, bench_env(), lambda res: f"{res['pairs_per_s']:8.1f} pairs/s  loop "
                              f"{res['loop_pairs_per_s']:8.1f}  peak RSS {res['peak_rss_mib']:7.1f} MiB  "
                              f"loss {res['final_loss']:.4f}")

    med = medians(runs, ("pairs_per_s", "loop_pairs_per_s", "peak_rss_mib", "rss_after_imports_mib", "wall_s",
                         "final_loss"))
    for m in med.values():
        m["mfu"] = 6.0 * params * tokens_per_pair * m["loop_pairs_per_s"] / peak
    heads = headline(med, "pairs_per_s", "rlhf", "trl", TRL)
    loop = headline(med, "loop_pairs_per_s", "rlhf", "trl", TRL)
    ref = med["trl"]["pairs_per_s"]
    lines = ["| contender | pairs/s (end to end) | vs trl | loop pairs/s | MFU (loop) | peak RSS MiB | "
             "RSS after imports MiB |", "|---|---|---|---|---|---|---|"]
    for c, m in med.items():
        lines.append(f"| {c} | {m['pairs_per_s']:.1f} | {m['pairs_per_s'] / ref:.2f}x | {m['loop_pairs_per_s']:.1f} | "
                     f"{m['mfu']:.1%} | {m['peak_rss_mib']:.0f} | {m['rss_after_imports_mib']:.0f} |")
    table = "\n".join(lines)
    print(table)
    print(f"ratio (end-to-end pairs/s) rlhf / trl (defaults): {heads['ratio_vs_peer_default']:.2f}x; rlhf / "
          f"{heads['peer_fastest']} (TRL's fastest here): {heads['ratio_vs_peer_fastest']:.2f}x; loop: "
          f"{loop['ratio_vs_peer_default']:.2f}x / {loop['ratio_vs_peer_fastest']:.2f}x ({loop['peer_fastest']}); "
          f"load {os.getloadavg()[0]:.1f}")
    settings = {k: v for k, v in vars(args).items() if k not in ("worker", "model_dir", "data_file")}
    write_record(out, {**heads, "loop": loop, "stage": "dpo", "model": model, "shape": args.shape,
                       "parameters": params, "tokens_per_pair": tokens_per_pair, "peak_flops": peak,
                       "settings": settings, "median": med, "runs": runs, "table": table})


if __name__ == "__main__":
    main()
