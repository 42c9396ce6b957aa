"""Benchmark (not a test): SFT tokens/s and DPO pairs/s on 1 process vs 2 data-parallel processes, in one run.

    .venv/bin/python benchmarks/distributed_scaling.py                    # 3 interleaved repeats (~25 min on 2 shared cores)
    .venv/bin/python benchmarks/distributed_scaling.py --repeats 5 --sft_steps 40 --dpo_steps 30

Every configuration does the same work on the same data order: one optimizer step sees the same global batch
(1 process x batch 2b, or 2 processes x batch b; group_by_length off so the order does not depend on b). That
is strong scaling on one machine. ``--configs`` lists ``PROCESSESxTHREADS`` (torch threads per process); the
default ``1x1,1x2,2x1`` compares one process on one core, one process with 2 intra-op threads on both cores,
and 2 data-parallel processes with one thread each (the CLI's default under `accelerate launch` on 2 cores). The model is the
sentiment base architecture (Llama, 4 layers, width 128, 1.1M parameters, random init), the data the task's
SFT demonstrations and preference pairs drawn from its grammar (labelled by the gold judge); fp32.

Each run is a fresh `rlhf sft` / `rlhf dpo` subprocess (the 2-process one through `accelerate launch
--config_file configs/accelerate/multi_cpu.yaml`), interleaved (1, 2, 2, 1, ...) ``--repeats`` times, since
the machine is shared and noisy; the table shows the median and the range. Throughput is over the training
loop's wall time as the engine measures it (``loop_time_s`` in summary.json: data, forward/backward, the
gradient all-reduce, optimizer step, logging; the model load, DPO's reference pass and the final save are
outside). ``wall_s`` is the whole command, process start-up included.

A probe also times the gloo all-reduce of a gradient-sized fp32 tensor between the 2 processes, to split a
data-parallel step into compute and communication (docs/distributed.md discusses what bounds the scaling).
Results go to benchmarks/results/distributed_scaling.json.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _accelerate_config(work: Path) -> Path:
    import yaml

    cfg = yaml.safe_load((ROOT / "configs" / "accelerate" / "multi_cpu.yaml").read_text())
    cfg["main_process_port"] = _free_port()
    path = work / "multi_cpu.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def _prepare(work: Path, n_sft: int, n_pairs: int) -> dict[str, str]:
    """A saved random tiny Llama (the sentiment base architecture), SFT rows and preference pairs."""
    sys.path.insert(0, str(ROOT))
    from rlhf.models import build_tiny_lm, count_parameters, save_model
    from rlhf.tasks.sentiment import build_tokenizer, gold_score, sample_review, write_task

    task = write_task(work / "task", seed=0, n_corpus=20, n_sft_train=n_sft, n_sft_test=10, n_rl_train=1, n_rl_test=1)
    tok = build_tokenizer()
    model = build_tiny_lm(tok, "llama", hidden_size=128, num_layers=4, num_heads=4, intermediate_size=512,
                          max_position_embeddings=128, seed=0)
    save_model(model, tok, work / "model")
    rng, pairs = random.Random(0), []
    while len(pairs) < n_pairs:  # two completions of one opening, the more positive (gold judge) chosen
        prompt, a = sample_review(rng)
        for _ in range(50):  # a second completion of the same opening
            p2, b = sample_review(rng)
            if p2 == prompt and b != a:
                break
        else:
            continue
        ga, gb = gold_score([a, b])
        if a != b and ga != gb:
            chosen, rejected = (a, b) if ga > gb else (b, a)
            pairs.append({"prompt": prompt, "chosen": chosen, "rejected": rejected})
    (work / "pairs.jsonl").write_text("".join(json.dumps(p) + "\n" for p in pairs))
    return {"model": str(work / "model"), "sft": task["sft_train"], "pairs": str(work / "pairs.jsonl"),
            "num_parameters": count_parameters(model)}


def _run(stage: str, processes: int, threads: int, data: dict, args: argparse.Namespace, work: Path, tag: str
         ) -> dict:
    out = work / f"{stage}-{processes}x{threads}-{tag}"
    per_process = (args.sft_batch if stage == "sft" else args.dpo_batch) // processes
    common = ["--output_dir", str(out), "--model", data["model"], "--eval_data", "null", "--batch_size",
              str(per_process), "--group_by_length", "false", "--log_every", "10", "--save_every", "0",
              "--tensorboard", "false", "--lr_scheduler", "constant", "--warmup_ratio", "0"]
    if stage == "sft":
        common += ["--train_data", data["sft"], "--max_steps", str(args.sft_steps), "--max_length", "64"]
    else:
        common += ["--train_data", data["pairs"], "--max_steps", str(args.dpo_steps), "--max_length", "96",
                   "--save_models", "false", "--ref_batch_size", "64"]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1", "TOKENIZERS_PARALLELISM": "false"}
    if processes == 1:
        cmd = [sys.executable, "-m", "cli.main", stage, *common, "--threads", str(threads)]
    else:
        env["RLHF_THREADS"] = str(threads)
        cmd = [sys.executable, "-m", "accelerate.commands.launch", "--config_file", str(args.accelerate_config),
               "-m", "cli.main", stage, *common]
    t = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t
    if proc.returncode != 0:
        raise SystemExit(f"{stage} on {processes} process(es) failed:\n{proc.stderr[-3000:]}")
    s = json.loads((out / "summary.json").read_text())
    assert s["num_processes"] == processes, s["num_processes"]
    steps, loop = s["steps"], s["loop_time_s"]
    row = {"stage": stage, "config": f"{processes}x{threads}", "processes": processes, "threads": threads,
           "batch_per_process": per_process, "steps": steps,
           "loop_time_s": loop, "train_time_s": s["train_time_s"], "wall_s": wall,
           "tokens_per_s": s["train_tokens"] / loop, "step_ms": 1000 * loop / steps}
    if stage == "dpo":
        row["pairs_per_s"] = steps * per_process * processes / loop
    return row


def _probe_allreduce(numel: int, args: argparse.Namespace) -> dict:
    """Time the gloo all-reduce of ``numel`` fp32 values between 2 launched processes (median of 30)."""
    cmd = [sys.executable, "-m", "accelerate.commands.launch", "--config_file", str(args.accelerate_config),
           str(Path(__file__).resolve()), "--allreduce_worker", str(numel)]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True,
                          env={**os.environ, "RLHF_THREADS": "1"})
    for line in proc.stdout.splitlines():
        if line.startswith("ALLREDUCE "):
            return json.loads(line[len("ALLREDUCE "):])
    raise SystemExit(f"all-reduce probe failed:\n{proc.stderr[-2000:]}")


def _allreduce_worker(numel: int) -> None:
    import torch
    import torch.distributed as dist
    from accelerate import PartialState

    torch.set_num_threads(int(os.environ.get("RLHF_THREADS", "1")))
    state = PartialState(cpu=True)
    x = torch.ones(numel)
    times = []
    for i in range(35):
        dist.barrier()
        t = time.perf_counter()
        dist.all_reduce(x)
        if i >= 5:
            times.append(time.perf_counter() - t)
    if state.is_main_process:
        print("ALLREDUCE " + json.dumps({"numel": numel, "bytes": 4 * numel, "median_ms": 1000 * statistics.median(times),
                                         "min_ms": 1000 * min(times)}), flush=True)
    dist.destroy_process_group()


def _summary(rows: list[dict], configs: list[str]) -> list[dict]:
    out = []
    for stage, key in (("sft", "tokens_per_s"), ("dpo", "pairs_per_s")):
        base = None
        for c in configs:
            mine = [r for r in rows if r["stage"] == stage and r["config"] == c]
            vals = [r[key] for r in mine]
            s = {"stage": stage, "config": c, "metric": key, "median": statistics.median(vals), "min": min(vals),
                 "max": max(vals), "step_ms_median": statistics.median(r["step_ms"] for r in mine),
                 "wall_s_median": statistics.median(r["wall_s"] for r in mine)}
            base = base or s["median"]
            s["speedup_vs_first"] = s["median"] / base
            out.append(s)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--sft_steps", type=int, default=30)
    ap.add_argument("--dpo_steps", type=int, default=20)
    ap.add_argument("--sft_batch", type=int, default=64, help="global SFT batch (examples per optimizer step)")
    ap.add_argument("--dpo_batch", type=int, default=32, help="global DPO batch (pairs per optimizer step)")
    ap.add_argument("--configs", default="1x1,1x2,2x1", help="PROCESSESxTHREADS_PER_PROCESS, comma-separated")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "distributed_scaling.json"))
    ap.add_argument("--allreduce_worker", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.allreduce_worker is not None:
        return _allreduce_worker(args.allreduce_worker)

    with tempfile.TemporaryDirectory(prefix="rlhf-dist-bench-") as tmp:
        work = Path(tmp)
        data = _prepare(work, n_sft=max(2000, args.sft_batch * args.sft_steps), n_pairs=args.dpo_batch * args.dpo_steps)
        args.accelerate_config = _accelerate_config(work)
        configs = args.configs.split(",")
        rows: list[dict] = []
        for r in range(args.repeats):
            order = configs if r % 2 == 0 else configs[::-1]  # interleaved: drifts in the machine's load hit all
            for stage in ("sft", "dpo"):
                for c in order:
                    n, t = (int(v) for v in c.split("x"))
                    row = _run(stage, n, t, data, args, work, tag=str(r))
                    rows.append(row)
                    print(f"repeat {r} {stage} {c}: " + ", ".join(f"{k} {v:.4g}" for k, v in row.items()
                                                                  if isinstance(v, float)), file=sys.stderr)
        probe = _probe_allreduce(data["num_parameters"], args)
    result = {"machine": {"cpus": os.cpu_count(), "load_avg_at_end": os.getloadavg()},
              "num_parameters": data["num_parameters"], "args": {
                  k: v for k, v in vars(args).items() if k not in ("allreduce_worker", "accelerate_config", "out")},
              "summary": _summary(rows, configs), "allreduce_probe": probe, "runs": rows}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(f"\n{'stage':<5} {'procs x threads':>15} {'metric':<13} {'median':>10} {'range':>21} {'step ms':>8} "
          f"{'vs first':>8}")
    for s in result["summary"]:
        print(f"{s['stage']:<5} {s['config']:>15} {s['metric']:<13} {s['median']:>10.1f} "
              f"{s['min']:>10.1f}-{s['max']:<10.1f} {s['step_ms_median']:>8.1f} {s['speedup_vs_first']:>8.2f}")
    print(f"gloo all-reduce of {probe['bytes'] / 1e6:.1f} MB (the gradient): median {probe['median_ms']:.2f} ms")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
