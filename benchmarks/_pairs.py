"""What the speed benchmarks (sft_vs_trl, reward_vs_trl, dpo_vs_trl) share: the models (the demo's, or a
random-init model of SmolLM2-135M's shape), the pair file, the interleaved contender loop, the matmul peak for
MFU, and the JSON record with the two headline ratios."""

from __future__ import annotations

import argparse
import datetime
import json
import os
import random
import statistics
import subprocess
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "runs" / "demo"
# SmolLM2-135M (HuggingFaceTB/SmolLM2-135M config.json): the shape of the "real small model" regime, including
# its 49,152-entry vocabulary, so the LM head and its softmax cost what they cost there.
SMOLLM2_135M = dict(hidden_size=576, num_hidden_layers=30, num_attention_heads=9, num_key_value_heads=3,
                    intermediate_size=1536, vocab_size=49152)


def add_model_arguments(p: argparse.ArgumentParser) -> None:
    """``--shape`` (demo | 135m) and ``--model`` (a model directory, overrides the shape's model)."""
    p.add_argument("--shape", choices=["demo", "135m"], default="demo",
                   help="demo: the demo's trained models (runs/demo/sft, a 1.1M-parameter Llama; a random model of "
                   "that shape if absent); 135m: a random-init Llama of SmolLM2-135M's shape (134.5M parameters)")
    p.add_argument("--model", default="", help="model directory (overrides --shape's model)")


def resolve_model(args: argparse.Namespace, work: Path) -> str:
    """The model directory the contenders load: ``--model``, else the shape's (built into ``work`` if needed).

    ``demo``: the demo's SFT model (runs/demo/sft), else the sentiment chain's (runs/sentiment/sft), else a
    random tiny Llama of the same shape (throughput does not depend on the weights). ``135m``: a random-init
    Llama of SmolLM2-135M's exact shape (:data:`SMOLLM2_135M`) over the sentiment task's tokenizer (its 463 ids
    are the ones used; the other rows of the embedding are there for the head's real cost).
    """
    sys.path.insert(0, str(ROOT))
    if args.model:
        return args.model
    from rlhf.models import build_tiny_lm, save_model
    from rlhf.tasks.sentiment import build_tokenizer

    if args.shape == "demo":
        for cand in (DEMO / "sft", ROOT / "runs" / "sentiment" / "sft"):
            if (cand / "config.json").is_file():
                return str(cand)
        tok = build_tokenizer()
        save_model(build_tiny_lm(tok, seed=0), tok, work / "model")
        return str(work / "model")
    import torch
    from transformers import AutoModelForCausalLM, LlamaConfig

    tok = build_tokenizer()
    cfg = LlamaConfig(**SMOLLM2_135M, max_position_embeddings=256, tie_word_embeddings=True, rms_norm_eps=1e-5,
                      rope_theta=100000.0, pad_token_id=tok.pad_token_id, eos_token_id=tok.eos_token_id,
                      bos_token_id=tok.bos_token_id if tok.bos_token_id is not None else tok.eos_token_id)
    torch.manual_seed(0)
    save_model(AutoModelForCausalLM.from_config(cfg, dtype=torch.float32), tok, work / "model135m")
    return str(work / "model135m")


def count_params(model_dir: str) -> int:
    """Parameters of the model directory (tied embeddings once), read from its config without loading weights."""
    import torch
    from transformers import AutoConfig, AutoModelForCausalLM

    with torch.device("meta"):
        model = AutoModelForCausalLM.from_config(AutoConfig.from_pretrained(model_dir))
    return sum({id(p): p.numel() for p in model.parameters()}.values())


def prepare_pairs(args: argparse.Namespace, work: Path, *, space_prefix: bool = False) -> str:
    """A pair file of exactly ``args.steps * args.batch_size`` pairs.

    ``args.data``, else the demo's preference pairs (runs/demo/prefs/train.jsonl), else the sentiment chain's,
    topped up with pairs synthesised from the task's grammar (the more positive completion chosen).
    ``space_prefix``: start every response with a space, because TRL's DPO concatenates prompt and response as
    strings.
    """
    sys.path.insert(0, str(ROOT))
    from rlhf.tasks.sentiment import gold_score, sample_review

    n = args.steps * args.batch_size
    rows = []
    for source in ([Path(args.data)] if args.data else
                   [DEMO / "prefs" / "train.jsonl", ROOT / "runs" / "sentiment" / "preferences" / "train.jsonl"]):
        if source.is_file():
            rows = [json.loads(line) for line in source.read_text().splitlines() if line.strip()]
            break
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
    return str(data)


def prepare_model_and_pairs(args: argparse.Namespace, work: Path, *, space_prefix: bool = False) -> tuple[str, str]:
    """``(model directory, pair file)``: :func:`resolve_model` and :func:`prepare_pairs`."""
    return resolve_model(args, work), prepare_pairs(args, work, space_prefix=space_prefix)


def pair_tokens(model_dir: str, data: str, max_length: int) -> float:
    """Mean tokens a pair costs in the plain layout, ``(prompt + chosen) + (prompt + rejected)`` (EOS included),
    as :func:`rlhf.pairs.build_preference_dataset` tokenises the file: the work that MFU counts."""
    sys.path.insert(0, str(ROOT))
    from rlhf.models import load_tokenizer
    from rlhf.pairs import build_preference_dataset

    examples, _ = build_preference_dataset(data, load_tokenizer(model_dir), max_length=max_length, verbose=False)
    return statistics.mean(2 * len(e["prompt_ids"]) + len(e["chosen_ids"]) + len(e["rejected_ids"]) for e in examples)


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
            print(f"  repeat {r + 1} {c:28s} {describe(res)}", flush=True)
    return runs


def run_worker(worker: Callable[[argparse.Namespace], dict], args: argparse.Namespace) -> dict:
    """Run a contender with every temporary directory it makes (output dirs, saved models) inside one that is
    removed when it returns: a 135M-shape run writes half a gigabyte."""
    import tempfile

    with tempfile.TemporaryDirectory(prefix="bench_worker_") as tmp:
        tempfile.tempdir = tmp
        try:
            return worker(args)
        finally:
            tempfile.tempdir = None


def bench_env() -> dict[str, str]:
    """The subprocesses' environment: offline, quiet, the repository importable."""
    return {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1", "TOKENIZERS_PARALLELISM": "false",
            "TQDM_DISABLE": "1", "PYTHONPATH": str(ROOT)}


def peak_flops(threads: int) -> float:
    """The measured fp32 matmul peak (:func:`matmul_peak.measure_peak`) with the contenders' thread count."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from matmul_peak import measure_peak

    return measure_peak(threads=threads)["peak_flops"]


def announce(model: str, params: int, peak: float, args: argparse.Namespace, unit: str) -> None:
    """Print what the run compares: model, work per contender, threads, the matmul peak and the load now."""
    print(f"model {model} ({params:,} parameters); {args.steps} steps x {args.batch_size} {unit}, max_length "
          f"{args.max_length}, {args.threads} thread(s), {args.repeats} repeat(s); fp32 matmul peak "
          f"{peak / 1e9:.1f} GFLOP/s; load {os.getloadavg()[0]:.1f}", flush=True)


def headline(median: dict[str, dict[str, float]], metric: str, ours: str, peer_default: str,
             peers: Sequence[str]) -> dict:
    """The two headline ratios of a run, ours / peer on ``metric`` (higher is better for us):
    ``ratio_vs_peer_default`` against the peer at its defaults, ``ratio_vs_peer_fastest`` against the fastest of
    the peer's configurations that were run (``peer_fastest`` names it)."""
    present = [p for p in peers if p in median]
    fastest = max(present, key=lambda p: median[p][metric])
    return {"metric": metric, "ratio_vs_peer_default": median[ours][metric] / median[peer_default][metric],
            "ratio_vs_peer_fastest": median[ours][metric] / median[fastest][metric], "peer_fastest": fastest}


def medians(runs: dict[str, list[dict]], keys: Sequence[str]) -> dict[str, dict[str, float]]:
    """Per contender, the median over its repeats of each key."""
    return {c: {k: statistics.median(x[k] for x in rs) if all(x[k] is not None for x in rs) else None
                for k in keys if all(k in x for x in rs)} for c, rs in runs.items()}


def write_record(out: str, record: dict) -> None:
    """Write the JSON record (the date and the load average added) and say where."""
    record = {"date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
              "load_average_1_5_15": list(os.getloadavg()), **record}
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    Path(out).write_text(json.dumps(record, indent=2) + "\n")
    print(f"wrote {out}")
