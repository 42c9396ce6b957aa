"""Measured matrix-multiply peak of this machine, the denominator of every benchmark's MFU.

    .venv/bin/python benchmarks/matmul_peak.py                  # fp32, 1 thread, square sizes 256..2048
    .venv/bin/python benchmarks/matmul_peak.py --threads 2 --dtype bfloat16

MFU (model FLOPs utilisation, Chowdhery et al. 2022, PaLM, appendix B) is the arithmetic a training step needs,
``6 x parameters x tokens/s`` (forward 2, backward 4 FLOPs per parameter per token; attention's own FLOPs left
out, as in that definition), over the peak the hardware reaches. The peak is measured rather than taken from a
data sheet: the best of ``--repeats`` timed ``torch.mm`` calls of ``n x n`` matrices for each size, the maximum
over sizes, in the dtype and with the thread count the benchmarks use. :func:`measure_peak` is what the other
benchmark scripts import.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
SIZES = (256, 512, 1024, 2048)


def measure_peak(dtype: torch.dtype = torch.float32, threads: int = 1, sizes: tuple[int, ...] = SIZES,
                 repeats: int = 5, min_seconds: float = 0.05) -> dict:
    """``{"peak_flops": best FLOP/s over sizes, "by_size": {n: FLOP/s}, ...}`` of ``torch.mm`` on the CPU.

    Each timing runs enough back-to-back products to last ``min_seconds`` (so small sizes are not timer
    noise); the best of ``repeats`` timings is kept, since on a shared machine the slow ones measure the
    other jobs, not the hardware.
    """
    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        by_size = {}
        for n in sizes:
            a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
            torch.mm(a, b)  # warm-up (allocations, kernel selection)
            t = time.perf_counter()
            torch.mm(a, b)
            per = max(time.perf_counter() - t, 1e-6)
            inner = max(1, int(min_seconds / per))
            best = float("inf")
            for _ in range(repeats):
                t = time.perf_counter()
                for _ in range(inner):
                    torch.mm(a, b)
                best = min(best, (time.perf_counter() - t) / inner)
            by_size[n] = 2 * n ** 3 / best
    finally:
        torch.set_num_threads(old)
    return {"peak_flops": max(by_size.values()), "by_size": by_size, "dtype": str(dtype).replace("torch.", ""),
            "threads": threads}


def mfu(params: int, tokens_per_second: float, peak_flops: float) -> float:
    """Training MFU: ``6 x params x tokens/s / peak`` (PaLM's definition, attention FLOPs excluded)."""
    return 6.0 * params * tokens_per_second / peak_flops


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--dtype", default="float32", choices=["float32", "bfloat16", "float16"])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "matmul_peak.json"))
    args = ap.parse_args()
    res = measure_peak(getattr(torch, args.dtype), args.threads, repeats=args.repeats)
    for n, f in res["by_size"].items():
        print(f"mm {n:5d} x {n:<5d} {args.dtype}, {args.threads} thread(s): {f / 1e9:8.1f} GFLOP/s")
    print(f"peak: {res['peak_flops'] / 1e9:.1f} GFLOP/s")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(res, indent=2) + "\n")


if __name__ == "__main__":
    main()
