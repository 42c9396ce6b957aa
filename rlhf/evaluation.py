"""Statistics of sampled responses and the evaluation table: the library `rlhf evaluate` and `rlhf report` share.

``mean_stderr`` (a mean and its standard error), ``distinct_n`` (Li et al. 2016), ``win_rate`` (ties 1/2),
``metrics_table`` (markdown, ``x ± se``) over :data:`COLUMNS`, and :func:`read_eval` for an ``eval.json``.
"""

from __future__ import annotations

import json
import math
import statistics
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from rl_core.infra.config import UserError

EVAL_FILE = "eval.json"
# (key, column header, format) of the table; a key absent from every row is left out.
COLUMNS = [
    ("gold_score", "gold", "{:+.3f}"),
    ("gold_score_delta", "Δgold vs ref", "{:+.3f}"),
    ("reward_score", "reward", "{:+.3f}"),
    ("kl", "KL", "{:.3f}"),
    ("win_rate_gold", "win(gold)", "{:.2f}"),
    ("win_rate_reward", "win(RM)", "{:.2f}"),
    ("distinct_1", "dist-1", "{:.3f}"),
    ("distinct_2", "dist-2", "{:.3f}"),
    ("mean_length", "length", "{:.1f}"),
    ("eos_rate", "EOS", "{:.2f}"),
    ("grammatical", "grammatical", "{:.2f}"),
]


def mean_stderr(values: Sequence[float]) -> tuple[float, float]:
    """Mean and standard error of the mean (0 for fewer than two values)."""
    if not values:
        return float("nan"), float("nan")
    m = statistics.fmean(values)
    se = statistics.stdev(values) / math.sqrt(len(values)) if len(values) > 1 else 0.0
    return m, se


def pearson(x: Sequence[float], y: Sequence[float]) -> float:
    """Pearson correlation of two equal-length sequences (0.0 when either is constant)."""
    n = len(x)
    mx, my = sum(x) / n, sum(y) / n
    sxy = sum((a - mx) * (b - my) for a, b in zip(x, y))
    sxx = sum((a - mx) ** 2 for a in x)
    syy = sum((b - my) ** 2 for b in y)
    return sxy / math.sqrt(sxx * syy) if sxx > 0 and syy > 0 else 0.0


def distinct_n(texts: Sequence[str], n: int) -> float:
    """Distinct n-grams / total n-grams over all texts (whitespace tokens); 0 when there are none.

    Naive form: ``grams = [tuple(w[i:i+n]) for w in words for i in range(len(w)-n+1)]; len(set(grams))/len(grams)``.
    """
    grams = [tuple(w[i:i + n]) for w in (t.split() for t in texts) for i in range(len(w) - n + 1)]
    return len(set(grams)) / len(grams) if grams else 0.0


def win_rate(scores: Sequence[float], reference_scores: Sequence[float]) -> float:
    """Fraction of pairs where ``scores[i] > reference_scores[i]``, ties counted 1/2."""
    if len(scores) != len(reference_scores):
        raise ValueError(f"{len(scores)} scores but {len(reference_scores)} reference scores")
    if not scores:
        return float("nan")
    return sum(1.0 if a > b else 0.5 if a == b else 0.0 for a, b in zip(scores, reference_scores)) / len(scores)


def metrics_table(results: Sequence[dict[str, Any]], *, columns: Sequence[tuple[str, str, str]] = COLUMNS,
                  stderr: bool = True) -> str:
    """A markdown table, one row per result (``{"name", "metrics"}``); ``x ± se`` where a stderr exists."""
    used = [c for c in columns if any(c[0] in r["metrics"] for r in results)]
    header = "| model | " + " | ".join(h for _, h, _ in used) + " |"
    lines = [header, "|" + "---|" * (len(used) + 1)]
    for r in results:
        cells = []
        for key, _, fmt in used:
            v = r["metrics"].get(key)
            if v is None or (isinstance(v, float) and math.isnan(v)):
                cells.append("-")
                continue
            cell = fmt.format(v)
            se = r["metrics"].get(f"{key}_stderr")
            if stderr and se is not None:
                cell += " ± " + fmt.format(se).lstrip("+")
            cells.append(cell)
        lines.append(f"| {r['name']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def read_eval(path: str | Path) -> dict[str, Any]:
    """Read an ``eval.json`` (a file or the directory holding it)."""
    p = Path(path)
    if p.is_dir():
        p = p / EVAL_FILE
    if not p.is_file():
        raise UserError(f"no evaluation at {p}")
    return json.loads(p.read_text())
