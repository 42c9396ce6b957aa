"""Benchmark (not a test): `rlhf reward` against TRL's RewardTrainer, same model, pairs, batch and max length.

    .venv/bin/python benchmarks/reward_vs_trl.py                         # demo SFT model + demo pairs, 3 repeats
    .venv/bin/python benchmarks/reward_vs_trl.py --shape 135m --steps 5 --batch_size 8 --repeats 2

Each contender trains for ``--steps`` optimizer steps of ``--batch_size`` pairs in a FRESH subprocess, from the
same initial weights (the model directory loaded as ``AutoModelForSequenceClassification(num_labels=1)``) on the
SAME token sequences: the pairs are tokenised once with :func:`rlhf.pairs.tokenize_pair` and TRL gets them
pre-tokenised (``chosen_ids`` / ``rejected_ids`` = prompt ids + response ids + EOS), so both see identical
inputs. Both do one forward over ``[chosen; rejected]`` per batch, fp32, AdamW, cosine schedule, no warm-up,
grad clipping 1.0, no evaluation, no checkpointing during the loop, seed 0.

Contenders (each library's defaults otherwise):

* ``rlhf`` -- :func:`rlhf.commands.reward.train_reward` with its defaults: length-grouped batches (``group_by_length``),
  and on pairs whose responses recur (the demo's: all 6 pairs of 4 responses per prompt) each prompt's pairs in
  one batch with each distinct response run once (``group_responses``; about 30 pairs a step of ``--batch_size``
  32, and its ``loop pairs/s`` counts the pairs it trained on);
* ``rlhf (no response grouping)`` (only when named) -- ``group_responses: false``: the pairs batched one by one;
* ``trl`` -- ``trl.RewardTrainer``: random batches (its default);
* ``trl (group_by_length)`` -- ``train_sampling_strategy="group_by_length"`` with a precomputed ``length`` column
  (and ``remove_unused_columns=False`` so the sampler can see it): transformers' ``LengthGroupedSampler``, TRL's
  fastest configuration for reward modelling (RewardConfig offers no padding-free or packing mode);
* ``rlhf (no grouping)`` (only when named in ``--contenders``) -- ``group_by_length: false``: random batches.

TRL settings that differ from its defaults (to match ours): ``bf16=False`` (we train in fp32),
``activation_checkpointing=False`` (TRL's RewardConfig turns it on by default; neither side checkpoints
activations), ``save_strategy="no"``, ``report_to=[]``, ``disable_tqdm=True``, ``logging_steps=10`` (ours logs
every 10 steps too), ``use_cpu=True`` when there is no GPU.

``loop pairs/s`` (the headline) is ``steps * batch_size`` over the training loop's wall time as each side measures
it: our ``summary.json`` ``train_pairs_per_second`` (loop wall time, data loading included, evaluation/saving
excluded) and TRL's ``train_runtime`` (its inner training loop, data loading and callbacks included).
``end-to-end pairs/s`` is over the whole worker call, from loading the model directory to the end of training
(our final checkpoint + HF save included, TRL saves nothing), so it is conservative for us. MFU is
``6 x parameters x (2 x prompt + chosen + rejected tokens per pair) x loop pairs/s`` over the measured fp32
matmul peak (``benchmarks/matmul_peak.py``): the FLOPs of the plain work, whatever a contender skips.

Writes ``--out`` (default ``benchmarks/results/reward_vs_trl[_135m].json``) with ``ratio_vs_peer_default``
(rlhf / trl, loop pairs/s) and ``ratio_vs_peer_fastest`` (rlhf / the fastest TRL configuration) at the top level.
"""

from __future__ import annotations

import argparse
import json
import os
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
TRL = ["trl", "trl (group_by_length)", "trl (bf16)", "trl (bf16 + group_by_length)", "trl (bf16 + eager + group_by_length)"]
# The "(bf16)" contenders train under bf16 autocast, which is TRL's own default (RewardConfig.bf16 is True unless
# fp16 is set, on CPU too); the others are fp32 like ours (benchmarks/README.md).
# "rlhf (no response grouping)": group_responses false, the pairs batched one by one even where responses recur
CONTENDERS = ["rlhf", *TRL, "rlhf (no grouping)", "rlhf (no response grouping)", "rlhf (bf16)"]
DEFAULT_CONTENDERS = ["rlhf", *TRL]


# ----------------------------------------------------------------------------- workers (one per subprocess)
def _worker(args: argparse.Namespace) -> dict:
    import torch

    torch.set_num_threads(args.threads)
    sys.path.insert(0, str(ROOT))
    out = tempfile.mkdtemp(prefix="reward_bench_")
    n_pairs = args.steps * args.batch_size
    t0 = time.perf_counter()
    if args.worker.startswith("rlhf"):
        from rlhf.commands.reward import RewardConfig, train_reward

        cfg = RewardConfig(output_dir=out, model=args.model_dir, train_data=args.data_file, eval_data=None,
                           batch_size=args.batch_size, max_steps=args.steps, max_length=args.max_length, lr=args.lr,
                           lr_scheduler="cosine", warmup_ratio=0.0, max_grad_norm=1.0, seed=0, log_every=10,
                           save_every=0, tensorboard=False, group_by_length=args.worker != "rlhf (no grouping)",
                           group_responses=args.worker != "rlhf (no response grouping)",
                           precision="bf16" if "bf16" in args.worker else "fp32")
        summary = train_reward(cfg)
        wall = time.perf_counter() - t0
        loop_pps = summary["train_pairs_per_second"]
        loss = summary["train_loss"]
    else:
        import transformers
        from datasets import Dataset
        from trl import RewardConfig, RewardTrainer

        from rlhf.models import load_reward_model, load_tokenizer
        from rlhf.pairs import build_preference_dataset, pair_length

        transformers.logging.set_verbosity_error()
        tok = load_tokenizer(args.model_dir, padding_side="right")
        model = load_reward_model(args.model_dir, tok)
        if "eager" in args.worker:  # transformers' eager attention (SDPA's bf16 backward is slow on CPU)
            model.set_attn_implementation("eager")
        examples, _ = build_preference_dataset(args.data_file, tok, max_length=args.max_length, verbose=False)
        dataset = Dataset.from_list([{"chosen_ids": e["prompt_ids"] + e["chosen_ids"],
                                      "rejected_ids": e["prompt_ids"] + e["rejected_ids"],
                                      "length": pair_length(e)} for e in examples])
        grouped = "group_by_length" in args.worker
        extra = dict(train_sampling_strategy="group_by_length", length_column_name="length",
                     remove_unused_columns=False) if grouped else {}
        targs = RewardConfig(**extra, output_dir=out, per_device_train_batch_size=args.batch_size, max_steps=args.steps,
                             max_length=args.max_length, learning_rate=args.lr, lr_scheduler_type="cosine",
                             warmup_steps=0, weight_decay=0.0, max_grad_norm=1.0, seed=0, bf16="bf16" in args.worker,
                             activation_checkpointing=False, use_cpu=not torch.cuda.is_available(), report_to=[],
                             save_strategy="no", logging_steps=10, disable_tqdm=True, dataloader_num_workers=0)
        trainer = RewardTrainer(model=model, args=targs, train_dataset=dataset, processing_class=tok)
        result = trainer.train()
        wall = time.perf_counter() - t0
        loop_pps = n_pairs / result.metrics["train_runtime"]
        loss = result.training_loss
    return {"contender": args.worker, "pairs": n_pairs, "wall_s": wall, "pairs_per_s": n_pairs / wall,
            "loop_pairs_per_s": loop_pps, "final_loss": loss}


# ----------------------------------------------------------------------------- driver
def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_model_arguments(p)
    p.add_argument("--data", default="", help="preference jsonl (default: runs/demo/prefs/train.jsonl, else pairs "
                   "sampled from the task grammar)")
    p.add_argument("--steps", type=int, default=60)
    p.add_argument("--batch_size", type=int, default=32)
    p.add_argument("--max_length", type=int, default=96)
    p.add_argument("--lr", type=float, default=1e-4)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--contenders", default=",".join(DEFAULT_CONTENDERS),
                   help="comma-separated subset of " + ", ".join(CONTENDERS))
    p.add_argument("--out", default="", help="JSON record (default benchmarks/results/reward_vs_trl[_135m].json)")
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
    out = args.out or str(ROOT / "benchmarks" / "results" / f"reward_vs_trl{'_135m' if args.shape == '135m' else ''}.json")
    with tempfile.TemporaryDirectory(prefix="reward_bench_data_") as tmp:
        model, data = prepare_model_and_pairs(args, Path(tmp))
        params, peak = count_params(model), peak_flops(args.threads)
        tokens_per_pair = pair_tokens(model, data, args.max_length)
        announce(model, params, peak, args, "pairs")
        runs = run_contenders(__file__, contenders, args, ("steps", "batch_size", "max_length", "lr", "threads"),
                              model, data, bench_env(), lambda res: f"loop {res['loop_pairs_per_s']:8.1f} pairs/s   "
                              f"end to end {res['pairs_per_s']:8.1f} pairs/s   final loss {res['final_loss']:.4f}")

    med = medians(runs, ("loop_pairs_per_s", "pairs_per_s", "final_loss"))
    for m in med.values():  # MFU of the work: 6 N x (prompt + chosen + prompt + rejected tokens) per second
        m["mfu"] = 6.0 * params * tokens_per_pair * m["loop_pairs_per_s"] / peak
    heads = headline(med, "loop_pairs_per_s", "rlhf", "trl", TRL)
    ref = med["trl"]
    lines = ["| contender | loop pairs/s | vs trl | end-to-end pairs/s | vs trl | MFU | final train loss |",
             "|---|---|---|---|---|---|---|"]
    for c, m in med.items():
        lines.append(f"| {c} | {m['loop_pairs_per_s']:.1f} | {m['loop_pairs_per_s'] / ref['loop_pairs_per_s']:.2f}x | "
                     f"{m['pairs_per_s']:.1f} | {m['pairs_per_s'] / ref['pairs_per_s']:.2f}x | {m['mfu']:.1%} | "
                     f"{m['final_loss']:.4f} |")
    print("\n".join(lines))
    print(f"ratio (loop pairs/s) rlhf / trl (defaults): {heads['ratio_vs_peer_default']:.2f}x; rlhf / "
          f"{heads['peer_fastest']} (TRL's fastest here): {heads['ratio_vs_peer_fastest']:.2f}x; "
          f"load {os.getloadavg()[0]:.1f}")
    settings = {k: v for k, v in vars(args).items() if k not in ("worker", "model_dir", "data_file")}
    write_record(out, {**heads, "stage": "reward", "model": model, "shape": args.shape, "parameters": params,
                       "tokens_per_pair": tokens_per_pair, "peak_flops": peak, "settings": settings, "median": med,
                       "runs": runs})


if __name__ == "__main__":
    main()
