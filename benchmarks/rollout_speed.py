"""Rollout throughput: our KV-cache sampler (rlhf.rollout.sample) vs transformers' model.generate, same batch.

Both sample the same prompts with the same settings (temperature, top-k, top-p, max_new_tokens, stop at EOS) from
the same model; throughput is response tokens (up to and including each row's first EOS) per second of wall
time, the median of ``--repeats`` timed runs after one warm-up, the contenders' runs interleaved. Also checks
that greedy decoding agrees token for token.

    .venv/bin/python benchmarks/rollout_speed.py                       # runs/demo/sft if it exists
    .venv/bin/python benchmarks/rollout_speed.py --model DIR --batch_sizes 16,64,256 --max_new_tokens 24

``generate`` runs at its defaults (dynamic KV cache) and with ``cache_implementation="static"`` (its
pre-allocated cache). Writes ``--out`` (default ``benchmarks/results/rollout_speed.json``) with
``ratio_vs_peer_default`` (ours / ``generate`` at batch 64) and ``ratio_vs_peer_fastest`` (ours / the faster of
the two ``generate`` configurations at batch 64) at the top level. Not a timed test: numbers depend on the
machine and its load (run it on an idle machine, `nice` otherwise).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402


def load(model_dir: str | None):
    from rlhf.models import build_tiny_lm, load_causal_lm, load_tokenizer
    from rlhf.tasks.sentiment import build_tokenizer

    if model_dir and Path(model_dir).is_dir():
        tok = load_tokenizer(model_dir, padding_side="left")
        return load_causal_lm(model_dir, tok).eval(), tok, model_dir
    tok = build_tokenizer()
    # The pipeline's base-model size (rlhf pretrain defaults), randomly initialised.
    return build_tiny_lm(tok, seed=0).eval(), tok, "random tiny llama (128 x 4 layers)"


def prompts_for(n: int, path: str) -> list[str]:
    if Path(path).is_file():
        rows = [json.loads(line)["prompt"] for line in Path(path).read_text().splitlines() if line.strip()]
    else:
        import random

        from rlhf.tasks.sentiment import sample_review

        rng = random.Random(0)
        rows = [sample_review(rng)[0] for _ in range(256)]
    return [rows[i % len(rows)] for i in range(n)]


def timed(fns: dict, repeats: int) -> dict[str, tuple[float, object]]:
    """``name -> (median seconds, last output)`` of each function: one warm-up call each, then ``repeats``
    rounds calling every function once in turn, so that a slow spell of a shared machine falls on all of them
    alike rather than on whichever ran then."""
    for fn in fns.values():
        fn()  # warm-up
    times: dict[str, list[float]] = {name: [] for name in fns}
    out: dict[str, object] = {}
    for _ in range(repeats):
        for name, fn in fns.items():
            t = time.perf_counter()
            out[name] = fn()
            times[name].append(time.perf_counter() - t)
    return {name: (statistics.median(times[name]), out[name]) for name in fns}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="runs/demo/sft")
    ap.add_argument("--prompts", default="runs/demo/task/rl_prompts_test.jsonl")
    ap.add_argument("--batch_sizes", default="16,64,256")
    ap.add_argument("--max_new_tokens", type=int, default=24)
    ap.add_argument("--temperature", type=float, default=1.0)
    ap.add_argument("--top_k", type=int, default=0)
    ap.add_argument("--top_p", type=float, default=1.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "rollout_speed.json"),
                    help="JSON record")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    from rlhf.fast_forward import set_fast_forward
    from rlhf.rollout import encode_prompts, sample
    from rlhf.sequence import response_mask_after_eos

    model, tok, name = load(args.model)
    eos, pad = tok.eos_token_id, tok.pad_token_id
    kw = dict(max_new_tokens=args.max_new_tokens, temperature=args.temperature, top_k=args.top_k, top_p=args.top_p)
    print(f"model: {name}; threads {args.threads}; max_new_tokens {args.max_new_tokens}; "
          f"temperature {args.temperature} top_k {args.top_k} top_p {args.top_p}")
    results = []
    for bs in [int(b) for b in args.batch_sizes.split(",")]:
        ids, attn, _ = encode_prompts(tok, prompts_for(bs, args.prompts))
        P = ids.shape[1]

        def ours(compact: bool = True, fast_forward: str = "auto"):
            torch.manual_seed(0)
            set_fast_forward(fast_forward)
            try:
                r = sample(model, ids, attn, eos_token_id=eos, pad_token_id=pad, compact=compact, **kw)
            finally:
                set_fast_forward("auto")
            return int(r.token_mask.sum())

        def hf(**extra):
            torch.manual_seed(0)
            with torch.no_grad():
                out = model.generate(input_ids=ids, attention_mask=attn, do_sample=True, eos_token_id=eos,
                                     pad_token_id=pad, **kw, **extra)
            return int(response_mask_after_eos(out[:, P:], eos).sum())

        runs = timed({"ours": ours, "no compaction": lambda: ours(False),
                      "HF forward": lambda: ours(fast_forward="off"),  # our loop on HF's forward
                      "generate": hf, "static": lambda: hf(cache_implementation="static")}, args.repeats)
        (t_ours, n_ours), (t_nocompact, n_nocompact), (t_hfwd, n_hfwd), (t_hf, n_hf), (t_static, n_static) = \
            runs["ours"], runs["no compaction"], runs["HF forward"], runs["generate"], runs["static"]
        # Greedy agreement on this batch (the same tokens, not just the same speed).
        r = sample(model, ids, attn, eos_token_id=eos, pad_token_id=pad, do_sample=False,
                   max_new_tokens=args.max_new_tokens)
        with torch.no_grad():
            g = model.generate(input_ids=ids, attention_mask=attn, do_sample=False, eos_token_id=eos,
                               pad_token_id=pad, max_new_tokens=args.max_new_tokens)
        agree = bool(torch.equal(r.input_ids, g[:, : r.input_ids.shape[1]]))
        row = {"batch_size": bs, "ours_tok_s": n_ours / t_ours, "ours_no_compaction_tok_s": n_nocompact / t_nocompact,
               "ours_hf_forward_tok_s": n_hfwd / t_hfwd,
               "generate_tok_s": n_hf / t_hf, "generate_static_tok_s": n_static / t_static,
               "speedup": (n_ours / t_ours) / (n_hf / t_hf),
               "speedup_vs_fastest": (n_ours / t_ours) / max(n_hf / t_hf, n_static / t_static),
               "ours_s": t_ours, "generate_s": t_hf, "tokens_ours": n_ours, "tokens_generate": n_hf,
               "greedy_identical": agree}
        results.append(row)
        print(f"batch {bs:4d}: ours {row['ours_tok_s']:9.0f} tok/s ({t_ours * 1000:7.1f} ms) | no compaction "
              f"{row['ours_no_compaction_tok_s']:9.0f} tok/s | HF forward {row['ours_hf_forward_tok_s']:9.0f} tok/s | generate {row['generate_tok_s']:9.0f} tok/s "
              f"({t_hf * 1000:7.1f} ms) | static cache {row['generate_static_tok_s']:9.0f} tok/s | speedup "
              f"x{row['speedup']:.2f} (vs the faster generate x{row['speedup_vs_fastest']:.2f}) | greedy identical: "
              f"{agree} | load {os.getloadavg()[0]:.1f}")
    at64 = next((r for r in results if r["batch_size"] == 64), None)
    record = {"date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "load_average_1_5_15": list(os.getloadavg()),
              "ratio_vs_peer_default": at64["speedup"] if at64 else None,
              "ratio_vs_peer_fastest": at64["speedup_vs_fastest"] if at64 else None,
              "model": name, "settings": vars(args), "results": results}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(record, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
