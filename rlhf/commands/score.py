"""``rlhf score``: score responses with a reward model, one pair from flags or a whole file.

- ``rlhf score --reward_model DIR --prompt "the movie was" --response "great ."`` prints the score;
- ``rlhf score --reward_model DIR --input FILE.jsonl [--output OUT.jsonl]`` scores rows with ``prompt`` and
  ``response`` (or ``completion``, as ``rlhf generate`` writes them) and writes JSON lines
  ``{"prompt", "response" (or "completion"), "score"}`` to ``--output`` or stdout.

Scoring goes through :class:`rlhf.reward_model.RewardModel`, so inputs are encoded exactly as in training.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from rl_core.infra.config import UserError, check, check_positive, option
from rl_core.infra.runs import atomic_write_text
from rlhf.data import load_rows, read_records, validate_field
from rlhf.reward_model import RewardModel


@dataclass
class ScoreConfig:
    """``rlhf score``: reward-model scores for one prompt/response or a file of them."""

    reward_model: str = option("runs/sentiment/reward", "reward model directory or hub id")
    prompt: str | None = option(None, "one prompt (with --response); may be empty")
    response: str | None = option(None, "the response to score (with --prompt)")
    input: str | None = option(None, "data file of rows with 'prompt' and 'response' (or 'completion')")
    input_split: str = option("train", "split of input (save_to_disk DatasetDicts and hub data sets)")
    output: str | None = option(None, "write JSON lines with a 'score' field here (default: stdout)")
    batch_size: int = option(32, "pairs per forward pass")
    device: str = option("auto", "auto (CUDA when available), cpu, cuda or cuda:N")
    dtype: Literal["float32", "bfloat16", "float16"] = option("float32", "weights dtype for scoring")
    skip_invalid: bool = option(False, "drop invalid rows of input (and count them) instead of stopping")

    def __post_init__(self) -> None:
        check_positive(self, "batch_size")
        check(bool(str(self.reward_model).strip()), "reward_model must not be empty")


def _read_input(cfg: ScoreConfig) -> tuple[list[Any], list[Any], str]:
    """Prompts, responses and the response field's name ("response" or "completion") of ``cfg.input``."""
    records = read_records(cfg.input, cfg.input_split)  # type: ignore[arg-type]
    first = next((r.value for r in records if r.value is not None), None) or {}
    field = "response" if "response" in first or "completion" not in first else "completion"
    rows = load_rows(cfg.input, fields={"prompt": "any", field: "text_or_messages"}, skip_invalid=cfg.skip_invalid,
                     records=records, check_row=_check_prompt)  # type: ignore[arg-type]
    if rows.n_invalid:
        print(f"warning: {cfg.input}: dropped {rows.n_invalid} invalid rows of {rows.n_read}, e.g. "
              + "; ".join(rows.invalid_examples), file=sys.stderr, flush=True)
    return [r["prompt"] for r in rows.rows], [r[field] for r in rows.rows], field


def _check_prompt(row: dict[str, Any]) -> tuple[str, str] | None:
    p = row["prompt"]
    if isinstance(p, str):  # an empty prompt is allowed: the response is scored on its own
        return None
    why = validate_field(p, "messages")
    return ("prompt", why) if why else None


def run_score(cfg: ScoreConfig) -> list[float]:
    """Score ``--prompt/--response`` (printed) or the rows of ``--input`` (JSON lines); returns the scores."""
    # 1. what to score: exactly one of a prompt/response pair and an input file
    single = cfg.prompt is not None or cfg.response is not None
    if single == (cfg.input is not None):
        raise UserError("give --prompt and --response, or --input FILE (not both)")
    if single:
        if cfg.response is None or cfg.prompt is None:
            raise UserError("--prompt and --response go together (use --prompt '' to score a response alone)")
        if not cfg.response.strip():
            raise UserError("--response is empty")
        prompts, responses, field = [cfg.prompt], [cfg.response], "response"
    else:
        if cfg.output and Path(cfg.output).resolve() == Path(cfg.input).resolve():  # type: ignore[arg-type]
            raise UserError("--output must differ from --input")
        prompts, responses, field = _read_input(cfg)

    # 2. the reward model (encodes exactly as in training) and the scores
    rm = RewardModel.from_pretrained(cfg.reward_model, device=cfg.device, dtype=cfg.dtype)
    scores = rm.score(prompts, responses, batch_size=cfg.batch_size)

    # 3. output: the number for one pair; JSON lines for a file
    if single:
        print(f"{scores[0]:.6f}")
        return scores
    lines = "".join(json.dumps({"prompt": p, field: r, "score": s}, ensure_ascii=False) + "\n"
                    for p, r, s in zip(prompts, responses, scores))
    if cfg.output:
        atomic_write_text(Path(cfg.output), lines)
        print(f"wrote {len(scores)} scores to {cfg.output}", file=sys.stderr)
    else:
        sys.stdout.write(lines)
        sys.stdout.flush()
    return scores
