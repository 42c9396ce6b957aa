"""Benchmark (not a test): LoRA and memory on a 135M-shape model, `rlhf sft` / `rlhf dpo` against TRL + PEFT.

    .venv/bin/python benchmarks/peft_vs_trl.py                          # 8 steps of batch 4, max_length 128, 2 threads
    .venv/bin/python benchmarks/peft_vs_trl.py --steps 6 --repeats 2 --stages dpo --variants full,lora

The model is a random-init Llama of SmolLM2-135M's shape (hidden 576, 30 layers, 9 heads, 3 KV heads,
intermediate 1536, tied embeddings) over a byte-level BPE tokenizer of ``--vocab`` tokens trained locally
(``tokenizers``) on the sentiment task's text and the project's source: about 108M parameters at 4000 tokens. The weights do not matter
for speed or memory; the shape does. The data are the task's reviews, several joined per example, so sequences
come near ``--max_length``: prompt/completion rows for SFT (loss on the completion), prompt/chosen/rejected
pairs for DPO.

Variants, each for ours and for TRL (SFTTrainer / DPOTrainer with a ``peft.LoraConfig``):

* ``full`` -- every weight trained, fp32 (DPO: ours precomputes the reference log-probs and frees the
  reference, TRL keeps a reference copy and runs it per batch, both their defaults);
* ``lora`` -- LoRA r 16, alpha 32, every linear layer but the head, dropout 0; the DPO reference is the model
  with its adapter disabled on both sides (no second copy);
* ``lora+gc`` -- the same with activation (gradient) checkpointing.

Every configuration runs in a FRESH subprocess, so its peak resident memory (``ru_maxrss``: torch's CPU
tensors included) is its own; configurations run interleaved, ``--repeats`` times; the tables give medians.
``s/step`` is each library's own training-loop time (our summary's ``loop_time_s``; TRL's ``train_runtime``)
over the steps -- for our DPO plus its reference pre-pass (``reference_pass_s``), since TRL computes the same
reference log-probs inside its loop; SFT ``tokens/s`` counts non-padding tokens; DPO ``pairs/s`` counts pairs.
Model loading and tokenisation are outside the loop time; the wall time of the whole call is reported too.
Results go to ``benchmarks/results/peft_vs_trl.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _pairs import run_contenders, run_worker  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
STAGES = ["sft", "dpo"]
VARIANTS = ["full", "lora", "lora+gc"]
SHAPE = dict(hidden_size=576, num_hidden_layers=30, num_attention_heads=9, num_key_value_heads=3,
             intermediate_size=1536, max_position_embeddings=2048, tie_word_embeddings=True, rms_norm_eps=1e-5,
             rope_theta=100000.0)
LORA = dict(r=16, alpha=32.0)


def _maxrss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


# ----------------------------------------------------------------------------- model and data (once, in the driver)
def _texts(n: int, seed: int) -> list[tuple[str, str]]:
    sys.path.insert(0, str(ROOT))
    from rlhf.tasks.sentiment import sample_review

    rng = random.Random(seed)
    return [sample_review(rng) for _ in range(n)]


def prepare(work: Path, args: argparse.Namespace) -> tuple[str, str, str]:
    """The saved 135M-shape model (with its tokenizer), an SFT file and a DPO pair file."""
    import torch
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import AutoModelForCausalLM, GenerationConfig, LlamaConfig, PreTrainedTokenizerFast

    reviews = _texts(4000, 0)
    bpe = Tokenizer(models.BPE())
    bpe.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    bpe.decoder = decoders.ByteLevel()
    # the task's few hundred words alone saturate near 1000 tokens; the project's own text fills the vocabulary
    extra = [f.read_text(errors="replace") for f in sorted((ROOT / "rlhf").rglob("*.py"))]
    bpe.train_from_iterator([f"{p} {c}" for p, c in reviews] + extra, trainers.BpeTrainer(
        vocab_size=args.vocab, special_tokens=["<|endoftext|>", "<pad>"], show_progress=False,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet()))
    tok = PreTrainedTokenizerFast(tokenizer_object=bpe, eos_token="<|endoftext|>", pad_token="<pad>")
    config = LlamaConfig(vocab_size=len(tok), eos_token_id=tok.eos_token_id, pad_token_id=tok.pad_token_id,
                         bos_token_id=tok.eos_token_id, **SHAPE)
    torch.manual_seed(0)
    model = AutoModelForCausalLM.from_config(config, dtype=torch.float32)
    model.generation_config = GenerationConfig(eos_token_id=tok.eos_token_id, pad_token_id=tok.pad_token_id)
    model.save_pretrained(str(work / "model"))
    tok.save_pretrained(str(work / "model"))
    n_params = sum(p.numel() for p in {id(p): p for p in model.parameters()}.values())

    # several reviews per example: prompt = one opening, completion/responses = k completions joined
    rng = random.Random(1)
    n = args.steps * args.batch_size
    k = args.reviews_per_example

    def response() -> str:
        return " " + " ".join(c for _, c in rng.sample(reviews, k))

    prompts = [p for p, _ in rng.sample(reviews, n)]
    (work / "sft.jsonl").write_text("".join(json.dumps({"prompt": p, "completion": response()}) + "\n"
                                            for p in prompts))
    (work / "pairs.jsonl").write_text("".join(json.dumps({"prompt": p, "chosen": response(), "rejected": response()})
                                              + "\n" for p in prompts))
    print(f"model: random-init Llama, SmolLM2-135M shape, {n_params / 1e6:.1f}M parameters, vocab {len(tok)}",
          flush=True)
    return str(work / "model"), str(work / "sft.jsonl"), str(work / "pairs.jsonl")


# ----------------------------------------------------------------------------- workers (one per subprocess)
def _ours(stage: str, variant: str, args: argparse.Namespace, out: str) -> dict:
    import accelerate  # noqa: F401  (imported before the clock, as TRL's worker imports trl first)
    import peft  # noqa: F401
    import transformers  # noqa: F401

    from rlhf.adapters import PeftConfig
    from rlhf.commands.dpo import DPOConfig, train_dpo
    from rlhf.commands.sft import SFTConfig, train_sft

    lora = variant != "full"
    common = dict(output_dir=out, model=args.model_dir, train_data=args.data_file, eval_data=None,
                  batch_size=args.batch_size, max_steps=args.steps, max_length=args.max_length, lr=args.lr,
                  lr_scheduler="constant", warmup_ratio=0.0, max_grad_norm=1.0, log_every=args.steps, save_every=0,
                  tensorboard=False, seed=0, group_by_length=False,
                  peft=PeftConfig(enabled=lora, **LORA), gradient_checkpointing=variant == "lora+gc",
                  release_memory=bool(args.release_memory), precision=args.precision)
    t0 = time.perf_counter()
    if stage == "sft":
        s = train_sft(SFTConfig(**common))
        wall = time.perf_counter() - t0
        return {"loop_s": s["loop_time_s"], "wall_s": wall, "tokens": s["train_tokens"], "loss": s["train_loss"]}
    s = train_dpo(DPOConfig(**common, beta=0.1, save_models=False, ref_batch_size=args.batch_size))
    wall = time.perf_counter() - t0
    # the reference log-probs: ours in a pre-pass before the loop, TRL's inside its loop (per batch): the same work,
    # so ours counts the pre-pass too
    return {"loop_s": s["loop_time_s"] + s["reference_pass_s"], "loop_only_s": s["loop_time_s"],
            "reference_pass_s": s["reference_pass_s"], "wall_s": wall, "loss": s["train"].get("train/loss")}


def _trl(stage: str, variant: str, args: argparse.Namespace, out: str) -> dict:
    import datasets
    import transformers
    from peft import LoraConfig
    from transformers import AutoModelForCausalLM, AutoTokenizer
    from trl import DPOConfig, DPOTrainer, SFTConfig, SFTTrainer

    transformers.logging.set_verbosity_error()
    lora = variant != "full"
    peft_config = LoraConfig(r=LORA["r"], lora_alpha=LORA["alpha"], lora_dropout=0.0, target_modules="all-linear",
                             task_type="CAUSAL_LM") if lora else None
    common = dict(output_dir=out, per_device_train_batch_size=args.batch_size, max_steps=args.steps,
                  learning_rate=args.lr, lr_scheduler_type="constant", warmup_steps=0, max_grad_norm=1.0,
                  weight_decay=0.0, seed=0, bf16=args.precision == "bf16", fp16=False, use_cpu=True, report_to=[], save_strategy="no",
                  logging_steps=args.steps, disable_tqdm=True, dataloader_num_workers=0, max_length=args.max_length,
                  gradient_checkpointing=variant == "lora+gc")
    t0 = time.perf_counter()
    tok = AutoTokenizer.from_pretrained(args.model_dir)
    model = AutoModelForCausalLM.from_pretrained(args.model_dir, attn_implementation=args.trl_attn)
    rows = [json.loads(line) for line in Path(args.data_file).read_text().splitlines()]
    ds = datasets.Dataset.from_list(rows)
    if stage == "sft":
        cfg = SFTConfig(**common, completion_only_loss=True, packing=False,
                        include_num_input_tokens_seen="non_padding")
        trainer = SFTTrainer(model=model, args=cfg, train_dataset=ds, processing_class=tok, peft_config=peft_config)
        result = trainer.train()
        wall = time.perf_counter() - t0
        return {"loop_s": result.metrics["train_runtime"], "wall_s": wall,
                "tokens": float(trainer.state.num_input_tokens_seen), "loss": result.training_loss}
    cfg = DPOConfig(**common, beta=0.1)
    trainer = DPOTrainer(model=model, args=cfg, train_dataset=ds, processing_class=tok, peft_config=peft_config)
    result = trainer.train()
    wall = time.perf_counter() - t0
    return {"loop_s": result.metrics["train_runtime"], "wall_s": wall, "loss": result.training_loss}


def _worker(args: argparse.Namespace) -> dict:
    import torch

    torch.set_num_threads(args.threads)
    sys.path.insert(0, str(ROOT))
    os.environ["TQDM_DISABLE"] = "1"
    stage, impl, variant = args.worker.split("/")
    out = tempfile.mkdtemp(prefix=f"peft_bench_{stage}_")
    res = (_ours if impl == "rlhf" else _trl)(stage, variant, args, out)
    res.update(contender=args.worker, steps=args.steps, s_per_step=res["loop_s"] / args.steps,
               peak_rss_mib=_maxrss_mib())
    if stage == "sft":
        res["tokens_per_s"] = res["tokens"] / res["loop_s"]
    else:
        res["pairs_per_s"] = args.steps * args.batch_size / res["loop_s"]
    return res


# ----------------------------------------------------------------------------- driver
def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=8, help="training steps (both libraries' first steps are slower: "
                   "at 4 steps TRL's LoRA SFT measured 1.20 s/step, at 8 0.72)")
    p.add_argument("--batch_size", type=int, default=4)
    p.add_argument("--precision", choices=("fp32", "bf16"), default="fp32",
                   help="both libraries: bf16 autocast (ours --precision bf16, TRL bf16=True); on a CPU with AMX "
                        "its matmuls run several times faster than fp32's")
    p.add_argument("--trl_attn", choices=("sdpa", "eager"), default="sdpa",
                   help="TRL's model's attn_implementation (transformers' default sdpa; in bf16 on CPU eager is "
                        "the faster: SDPA's bf16 backward is slow there)")
    p.add_argument("--max_length", type=int, default=128)
    p.add_argument("--vocab", type=int, default=4000)
    p.add_argument("--reviews_per_example", type=int, default=4, help="task completions joined per response")
    p.add_argument("--lr", type=float, default=1e-4)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--release_memory", type=int, default=0, help="1: ours with release_memory (glibc's mmap "
                   "threshold fixed at 128 KiB in our process only; TRL's process keeps glibc's default)")
    p.add_argument("--stages", default=",".join(STAGES))
    p.add_argument("--variants", default=",".join(VARIANTS))
    p.add_argument("--contenders", default="", help="run only these stage/impl/variant names (e.g. "
                   "dpo/rlhf/lora,dpo/trl/lora); default: every stage x variant x implementation")
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "peft_vs_trl.json"))
    p.add_argument("--worker", default="", help=argparse.SUPPRESS)
    p.add_argument("--model_dir", default="", help=argparse.SUPPRESS)
    p.add_argument("--data_file", default="", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.worker:
        # run_worker: the output directories (saved adapters and models) go in one removed at the end; without
        # it every contender left its 135M-shape outputs under /tmp
        print("RESULT " + json.dumps(run_worker(_worker, args)), flush=True)
        return

    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1", "TOKENIZERS_PARALLELISM": "false",
           "PYTHONPATH": str(ROOT), "TQDM_DISABLE": "1"}
    stages = [s for s in args.stages.split(",") if s]
    variants = [v for v in args.variants.split(",") if v]
    keys = ("steps", "batch_size", "max_length", "lr", "threads", "release_memory", "precision", "trl_attn")
    runs: dict[str, list[dict]] = {}
    with tempfile.TemporaryDirectory(prefix="peft_bench_data_") as tmp:
        model, sft_data, pairs = prepare(Path(tmp), args)
        print(f"{args.steps} steps x batch {args.batch_size}, max_length {args.max_length}, {args.threads} threads, "
              f"precision {args.precision}, TRL attention {args.trl_attn}, "
              f"{args.repeats} repeats, ours release_memory {bool(args.release_memory)}; load {os.getloadavg()[0]:.2f}", flush=True)
        for stage in stages:
            contenders = [f"{stage}/{impl}/{v}" for v in variants for impl in ("rlhf", "trl")]
            if args.contenders:
                contenders = [c for c in contenders if c in args.contenders.split(",")]
            if not contenders:
                continue
            rate = "tokens_per_s" if stage == "sft" else "pairs_per_s"
            runs |= run_contenders(__file__, contenders, args, keys, model, sft_data if stage == "sft" else pairs,
                                   env, lambda r, rate=rate: f"{r['s_per_step']:6.2f} s/step  {r[rate]:8.1f} "
                                   f"{rate.replace('_per_s', '/s')}  peak RSS {r['peak_rss_mib']:7.0f} MiB")
    load_after = os.getloadavg()[0]

    med = {c: {k: statistics.median(r[k] for r in rs) for k in rs[0] if isinstance(rs[0][k], (int, float))}
           for c, rs in runs.items()}
    lines = []
    for stage in stages:
        rate = "tokens_per_s" if stage == "sft" else "pairs_per_s"
        unit = rate.replace("_per_s", "/s")
        lines += [f"\n{stage.upper()}", f"| variant | impl | s/step | {unit} | peak RSS MiB | wall s |",
                  "|---|---|---:|---:|---:|---:|"]
        for v in variants:
            for impl in ("rlhf", "trl"):
                m = med.get(f"{stage}/{impl}/{v}")
                if m:
                    lines.append(f"| {v} | {impl} | {m['s_per_step']:.2f} | {m[rate]:.1f} | {m['peak_rss_mib']:.0f} "
                                 f"| {m['wall_s']:.1f} |")
        ratios = []
        for v in variants:
            ours, trl = med.get(f"{stage}/rlhf/{v}"), med.get(f"{stage}/trl/{v}")
            if ours and trl:
                ratios.append(f"{v}: {unit} ours/trl {ours[rate] / trl[rate]:.2f}x (wall time of the whole call "
                              f"trl/ours {trl['wall_s'] / ours['wall_s']:.2f}x), peak RSS ours/trl "
                              f"{ours['peak_rss_mib'] / trl['peak_rss_mib']:.2f}")
        full, lora = med.get(f"{stage}/rlhf/full"), med.get(f"{stage}/rlhf/lora")
        if full and lora:
            ratios.append(f"ours lora / ours full peak RSS: {lora['peak_rss_mib'] / full['peak_rss_mib']:.2f}")
        lines += [f"- {r}" for r in ratios]
    table = "\n".join(lines)
    print(table)
    print(f"load average 1 min: {load_after:.2f} at the end")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"settings": {k: v for k, v in vars(args).items()
                                                       if k not in ("worker", "model_dir", "data_file")},
                                          "shape": SHAPE, "lora": LORA, "median": med, "runs": runs,
                                          "load_end": load_after, "table": table}, indent=2))


if __name__ == "__main__":
    main()
