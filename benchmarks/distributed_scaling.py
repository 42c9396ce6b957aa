"""Benchmark (not a test): SFT tokens/s, DPO pairs/s and PPO prompts/s on 1 process vs 2 data-parallel processes
(DDP and FSDP2), in one run, with the share of a step the collectives take.

    .venv/bin/python benchmarks/distributed_scaling.py                    # 1 repeat of every stage and layout
    .venv/bin/python benchmarks/distributed_scaling.py --repeats 3 --stages sft,dpo --configs 1x1,1x2,2x1

Every configuration does the same work on the same data order: one optimizer step sees the same global batch
(1 process x batch 2b, or 2 processes x batch b; group_by_length off so the order does not depend on b). That
is strong scaling on one machine. ``--configs`` lists ``PROCESSESxTHREADS[:fsdp]`` (torch threads per process;
``:fsdp`` launches with configs/accelerate/fsdp_cpu.yaml -- parameters, gradients and optimizer state sharded per
decoder block -- instead of multi_cpu.yaml's DDP); the default ``1x1,2x1,2x1:fsdp`` compares one process on one
core with 2 processes of one thread each, replicated and sharded. The model is the sentiment base architecture
(Llama, 4 layers, width 128, 1.1M parameters, random init), the data the task's SFT demonstrations, preference
pairs drawn from its grammar (labelled by the gold judge) and its RL prompts; fp32. PPO samples
``--ppo_prompts`` prompts per step (``--ppo_new_tokens`` tokens each), scores them with the gold judge (a
function: no reward model) and learns with a value head, 2 epochs of one minibatch per process.

Each run is a fresh `rlhf sft` / `rlhf dpo` / `rlhf ppo` subprocess (the 2-process ones through `accelerate
launch`), interleaved (forward, then reversed order) ``--repeats`` times, since the machine is shared and noisy;
the table shows the median and the range. Throughput is over the training loop's wall time as the engine
measures it (``loop_time_s`` in summary.json: data, forward/backward, the collectives, optimizer step, logging,
PPO's sampling; the model load, DPO's reference pass, PPO's held-out evaluation and the final save are outside).
``wall_s`` is the whole command, process start-up included.

Probes time the gloo collectives of a parameter-sized fp32 tensor between the 2 processes: the all-reduce DDP
does once per optimizer step (SFT, DPO) or minibatch step (PPO), and the all-gather and reduce-scatter FSDP
does per micro-batch (an all-gather for the forward, another for the backward -- reshard_after_forward -- and a
reduce-scatter of the gradients; PPO adds one all-gather per rollout for sampling). The ``comm`` column is that
probe time times the collectives a step makes, over the measured step time: the share of a step the
communication takes when nothing overlaps it (gloo on CPU runs collectives on the calling thread).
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
LAUNCH_CONFIGS = {"ddp": "multi_cpu.yaml", "fsdp": "fsdp_cpu.yaml"}
METRICS = {"sft": "tokens_per_s", "dpo": "pairs_per_s", "ppo": "prompts_per_s"}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _accelerate_config(work: Path, mode: str) -> Path:
    """configs/accelerate/multi_cpu.yaml (ddp) or fsdp_cpu.yaml (fsdp) with a free port."""
    import yaml

    cfg = yaml.safe_load((ROOT / "configs" / "accelerate" / LAUNCH_CONFIGS[mode]).read_text())
    cfg["main_process_port"] = _free_port()
    path = work / f"{mode}.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def _prepare(work: Path, n_sft: int, n_pairs: int, n_prompts: int) -> dict[str, str]:
    """A saved random tiny Llama (the sentiment base architecture), SFT rows, preference pairs, RL prompts."""
    sys.path.insert(0, str(ROOT))
    from rlhf.models import build_tiny_lm, count_parameters, save_model
    from rlhf.tasks.sentiment import build_tokenizer, gold_score, sample_review, write_task

    task = write_task(work / "task", seed=0, n_corpus=20, n_sft_train=n_sft, n_sft_test=10, n_rl_train=n_prompts,
                      n_rl_test=1)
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
            "prompts": task["rl_prompts_train"], "num_parameters": count_parameters(model)}


def _parse(config: str) -> tuple[int, int, str]:
    """``PROCESSESxTHREADS[:fsdp]`` -> (processes, threads, mode)."""
    layout, _, mode = config.partition(":")
    n, t = (int(v) for v in layout.split("x"))
    mode = mode or "ddp"
    if mode not in LAUNCH_CONFIGS:
        raise SystemExit(f"--configs: unknown mode {mode!r} in {config!r} (ddp or fsdp)")
    return n, t, mode


def _run(stage: str, config: str, data: dict, args: argparse.Namespace, work: Path, tag: str) -> dict:
    processes, threads, mode = _parse(config)
    out = work / f"{stage}-{config.replace(':', '-')}-{tag}"
    per_process = {"sft": args.sft_batch, "dpo": args.dpo_batch, "ppo": args.ppo_prompts}[stage] // processes
    common = ["--output_dir", str(out), "--model", data["model"], "--batch_size", str(per_process),
              "--group_by_length", "false", "--save_every", "0", "--tensorboard", "false",
              "--lr_scheduler", "constant", "--warmup_ratio", "0"]
    if stage == "sft":
        common += ["--eval_data", "null", "--log_every", "10", "--train_data", data["sft"],
                   "--max_steps", str(args.sft_steps), "--max_length", "64"]
    elif stage == "dpo":
        common += ["--eval_data", "null", "--log_every", "10", "--train_data", data["pairs"],
                   "--max_steps", str(args.dpo_steps), "--max_length", "96", "--save_models", "false",
                   "--ref_batch_size", "64"]
    else:  # one minibatch per process per epoch: the same update whatever the split
        common += ["--train_prompts", data["prompts"], "--test_prompts", "null", "--max_steps", str(args.ppo_steps),
                   "--reward_model", "rlhf.tasks.sentiment:gold_judge", "--critic", "value_head",
                   "--max_new_tokens", str(args.ppo_new_tokens), "--ppo_epochs", "2",
                   "--minibatch_size", str(per_process), "--log_every", "1"]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1", "TOKENIZERS_PARALLELISM": "false"}
    if processes == 1:
        cmd = [sys.executable, "-m", "cli.main", stage, *common, "--threads", str(threads)]
    else:
        env["RLHF_THREADS"] = str(threads)
        cmd = [sys.executable, "-m", "accelerate.commands.launch", "--config_file", str(args.launch[mode]),
               "-m", "cli.main", stage, *common]
    t = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t
    if proc.returncode != 0:
        raise SystemExit(f"{stage} on {config} failed:\n{proc.stderr[-3000:]}")
    s = json.loads((out / "summary.json").read_text())
    assert s["num_processes"] == processes, s["num_processes"]
    steps, loop = s["steps"], s["loop_time_s"]
    row = {"stage": stage, "config": config, "processes": processes, "threads": threads, "mode": mode,
           "batch_per_process": per_process, "steps": steps,
           "loop_time_s": loop, "train_time_s": s["train_time_s"], "wall_s": wall, "step_ms": 1000 * loop / steps}
    if stage == "sft":
        row["tokens_per_s"] = s["train_tokens"] / loop
    elif stage == "dpo":
        row["pairs_per_s"] = steps * per_process * processes / loop
    else:
        row["prompts_per_s"] = steps * per_process * processes / loop
        row["rollout_s_per_step"] = s.get("train", {}).get("time/rollout_s")
    return row


def _collectives_per_step(stage: str, mode: str) -> dict[str, int]:
    """Parameter-sized collectives one optimizer step (SFT, DPO) or one PPO rollout step makes (grad_accum 1).

    DDP: one gradient all-reduce per optimizer step (PPO: per minibatch step: 2 epochs x 1 minibatch). FSDP2 with
    reshard_after_forward: per forward/backward an all-gather for the forward, one for the backward and a
    reduce-scatter of the gradients; PPO adds the all-gather of the sampling context and one for the no-grad
    value forward. (The per-step scalar all-reduces -- token counts, metrics -- are not counted.)"""
    if mode == "ddp":
        return {"all_reduce": 2 if stage == "ppo" else 1}
    if stage == "ppo":
        return {"all_gather": 2 + 2 * 2, "reduce_scatter": 2}
    return {"all_gather": 2, "reduce_scatter": 1}


def _probe(numel: int, args: argparse.Namespace) -> dict:
    """Time the gloo all-reduce, all-gather and reduce-scatter of ``numel`` fp32 values between 2 launched
    processes (median of 30 after 5 warm-ups each)."""
    cmd = [sys.executable, "-m", "accelerate.commands.launch", "--config_file", str(args.launch["ddp"]),
           str(Path(__file__).resolve()), "--probe_worker", str(numel)]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, env={**os.environ, "RLHF_THREADS": "1"})
    for line in proc.stdout.splitlines():
        if line.startswith("PROBE "):
            return json.loads(line[len("PROBE "):])
    raise SystemExit(f"collective probe failed:\n{proc.stderr[-2000:]}")


def _probe_worker(numel: int) -> None:
    import torch
    import torch.distributed as dist
    from accelerate import PartialState

    torch.set_num_threads(int(os.environ.get("RLHF_THREADS", "1")))
    state = PartialState(cpu=True)
    world = dist.get_world_size()
    numel -= numel % world
    full, shard = torch.ones(numel), torch.ones(numel // world)
    ops = {"all_reduce": lambda: dist.all_reduce(full),
           "all_gather": lambda: dist.all_gather_into_tensor(full, shard),
           "reduce_scatter": lambda: dist.reduce_scatter_tensor(shard, full)}
    result = {"numel": numel, "bytes": 4 * numel}
    for name, op in ops.items():
        times = []
        for i in range(35):
            dist.barrier()
            t = time.perf_counter()
            op()
            if i >= 5:
                times.append(time.perf_counter() - t)
        result[f"{name}_ms"] = 1000 * statistics.median(times)
    if state.is_main_process:
        print("PROBE " + json.dumps(result), flush=True)
    dist.destroy_process_group()


def _summary(rows: list[dict], configs: list[str], stages: list[str], probe: dict) -> list[dict]:
    out = []
    for stage in stages:
        key, base = METRICS[stage], None
        for c in configs:
            mine = [r for r in rows if r["stage"] == stage and r["config"] == c]
            vals = [r[key] for r in mine]
            n, _, mode = _parse(c)
            step_ms = statistics.median(r["step_ms"] for r in mine)
            comm_ms = 0.0 if n == 1 else sum(k * probe[f"{op}_ms"] for op, k in _collectives_per_step(stage, mode).items())
            s = {"stage": stage, "config": c, "metric": key, "median": statistics.median(vals), "min": min(vals),
                 "max": max(vals), "step_ms_median": step_ms, "comm_ms_per_step": comm_ms,
                 "comm_share": comm_ms / step_ms, "wall_s_median": statistics.median(r["wall_s"] for r in mine)}
            base = base or s["median"]
            s["speedup_vs_first"] = s["median"] / base
            out.append(s)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--stages", default="sft,dpo,ppo", help="comma-separated: sft, dpo, ppo")
    ap.add_argument("--sft_steps", type=int, default=15)
    ap.add_argument("--dpo_steps", type=int, default=10)
    ap.add_argument("--ppo_steps", type=int, default=4)
    ap.add_argument("--sft_batch", type=int, default=64, help="global SFT batch (examples per optimizer step)")
    ap.add_argument("--dpo_batch", type=int, default=32, help="global DPO batch (pairs per optimizer step)")
    ap.add_argument("--ppo_prompts", type=int, default=32, help="global PPO batch (prompts per rollout step)")
    ap.add_argument("--ppo_new_tokens", type=int, default=16)
    ap.add_argument("--configs", default="1x1,2x1,2x1:fsdp", help="PROCESSESxTHREADS[:fsdp], comma-separated")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "distributed_scaling.json"))
    ap.add_argument("--probe_worker", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.probe_worker is not None:
        return _probe_worker(args.probe_worker)
    stages = args.stages.split(",")
    if set(stages) - set(METRICS):
        raise SystemExit(f"--stages: choose from {', '.join(METRICS)}")

    with tempfile.TemporaryDirectory(prefix="rlhf-dist-bench-") as tmp:
        work = Path(tmp)
        data = _prepare(work, n_sft=max(2000, args.sft_batch * args.sft_steps), n_pairs=args.dpo_batch * args.dpo_steps,
                        n_prompts=args.ppo_prompts * args.ppo_steps)
        args.launch = {mode: _accelerate_config(work, mode) for mode in LAUNCH_CONFIGS}
        configs = args.configs.split(",")
        for c in configs:
            _parse(c)
        load_start = os.getloadavg()
        rows: list[dict] = []
        for r in range(args.repeats):
            order = configs if r % 2 == 0 else configs[::-1]  # interleaved: drifts in the machine's load hit all
            for stage in stages:
                for c in order:
                    row = _run(stage, c, data, args, work, tag=str(r))
                    rows.append(row)
                    print(f"repeat {r} {stage} {c}: " + ", ".join(f"{k} {v:.4g}" for k, v in row.items()
                                                                  if isinstance(v, float)), file=sys.stderr)
        probe = _probe(data["num_parameters"], args)
    result = {"machine": {"cpus": os.cpu_count(), "load_avg_at_start": load_start, "load_avg_at_end": os.getloadavg()},
              "num_parameters": data["num_parameters"], "args": {
                  k: v for k, v in vars(args).items() if k not in ("probe_worker", "launch", "out")},
              "summary": _summary(rows, configs, stages, probe), "collective_probe": probe, "runs": rows}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(f"\n{'stage':<5} {'config':>10} {'metric':<13} {'median':>9} {'range':>19} {'step ms':>8} {'comm':>6} "
          f"{'vs first':>8}")
    for s in result["summary"]:
        print(f"{s['stage']:<5} {s['config']:>10} {s['metric']:<13} {s['median']:>9.1f} "
              f"{s['min']:>9.1f}-{s['max']:<9.1f} {s['step_ms_median']:>8.1f} {100 * s['comm_share']:>5.1f}% "
              f"{s['speedup_vs_first']:>8.2f}")
    print(f"gloo collectives of {probe['bytes'] / 1e6:.1f} MB (the parameters): all-reduce {probe['all_reduce_ms']:.2f} ms, "
          f"all-gather {probe['all_gather_ms']:.2f} ms, reduce-scatter {probe['reduce_scatter_ms']:.2f} ms; "
          f"load average {result['machine']['load_avg_at_start'][0]:.1f} -> {result['machine']['load_avg_at_end'][0]:.1f}")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
