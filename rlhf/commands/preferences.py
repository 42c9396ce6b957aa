"""Preference pairs: loading, validation, tokenisation and collation, and the `rlhf preferences` command.

A *pair* is a prompt and two responses, ``chosen`` preferred to ``rejected``. Accepted row shapes (the same
as TRL's preference formats):

- explicit prompt, text: ``{"prompt": str, "chosen": str, "rejected": str}``;
- explicit prompt, conversational: ``{"prompt": [messages], "chosen": [messages], "rejected": [messages]}``
  (``chosen``/``rejected`` usually one assistant message each);
- implicit prompt: ``{"chosen": ..., "rejected": ...}`` (text or conversational) where both hold the whole
  text/conversation; the shared prefix becomes the prompt, extracted with trl's ``maybe_extract_prompt``.
  For text, a split inside a word (``"... was g" + "reat ."`` vs ``"ood ."``, as TRL's character-level
  prefix gives) is moved back to the last whitespace, so prompt and responses tokenise on their own.

An optional numeric ``margin`` column is kept (the Bradley-Terry margin of that pair, as in TRL). Rows are
validated with :func:`rlhf.data.load_rows` (the SFT rules: a missing, empty or wrongly typed field or a
malformed JSON line is an error naming file, line and field; ``skip_invalid`` drops and counts), plus:
``chosen`` and ``rejected`` must be of the same kind (both text or both messages), and a pair whose
``chosen`` equals its ``rejected`` is invalid.

Tokenisation (:func:`tokenize_pair`, :func:`build_preference_dataset`) follows :mod:`rlhf.data`: no special
tokens are added; prompt and response are encoded separately and concatenated (conversational rows are
rendered with trl's ``apply_chat_template`` first), and EOS is appended to each response. An example is::

    {"prompt_ids": [int], "chosen_ids": [int], "rejected_ids": [int]}   (+ "margin", "p_chosen" when given)

where the response ids end with EOS. Truncation at ``max_length`` tokens per sequence (prompt + response):
``error`` stops, ``drop`` drops the pair, ``truncate`` first cuts the prompt from the LEFT (so both responses
and their final EOS, where a reward model reads its score, stay whole), then the responses' tails.
:class:`PreferenceStats` counts rows read/invalid and pairs truncated/dropped.

:class:`PreferenceCollator` pads a batch to ``[B, T]`` tensors (padding side explicit)::

    chosen_input_ids, chosen_attention_mask, chosen_response_mask,
    rejected_input_ids, rejected_attention_mask, rejected_response_mask   (+ margin, p_chosen [B])

``*_response_mask`` is 1 on the response tokens (EOS included), 0 on prompt and padding: DPO sums log-probs
with it through :func:`rlhf.sequence.summed_logprobs`; a reward model reads its score at the last real token.

The command (:func:`make_preferences`) builds a synthetic preference set for an embedded task: sample
``completions_per_prompt`` SFT completions per prompt, score them with the gold judge g, and label each pair
with a simulated annotator, P(a preferred to b) = sigmoid((g(a) - g(b)) / tau), seeded. Train pairs come from
train prompts and test pairs from test prompts only (no leakage).
"""

from __future__ import annotations

import math
import random
import sys
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import torch

from rl_core.infra.config import check, check_positive, option
from rlhf.data import (
    DataError,
    FieldKind,
    Truncation,
    encode_prompt_completion,
    is_conversational_value,
    load_rows,
    pad_sequences,
)

PAIR_FIELDS: dict[str, FieldKind] = {"chosen": "text_or_messages", "rejected": "text_or_messages"}
OPTIONAL_FIELDS: dict[str, FieldKind] = {"prompt": "text_or_messages", "margin": "float"}
# Per-pair numbers carried from rows to examples to batches ([B] float tensors): the Bradley-Terry margin, and the
# annotator's probability of the drawn label (simulated preferences), which evaluation uses.
PAIR_SCALARS = ("margin", "p_chosen")
SEQUENCE_KEYS = ("input_ids", "attention_mask", "response_mask")


# ----------------------------------------------------------------------------- rows
def _check_pair_row(row: dict[str, Any]) -> tuple[str, str] | None:
    """Cross-field rules of a preference row (``load_rows`` has checked each field on its own)."""
    chosen, rejected = row["chosen"], row["rejected"]
    if is_conversational_value(chosen) != is_conversational_value(rejected):
        return "rejected", "must be of the same kind as 'chosen' (both strings or both message lists)"
    prompt = row.get("prompt")
    if prompt is not None and is_conversational_value(prompt) and not is_conversational_value(chosen):
        return "chosen", "must be a message list when 'prompt' is one"
    if chosen == rejected:
        return "rejected", "is identical to 'chosen' (a preference pair needs two different responses)"
    return None


def split_implicit_prompt(chosen: Any, rejected: Any) -> tuple[Any, Any, Any]:
    """``(prompt, chosen, rejected)`` from two full texts/conversations sharing a prompt prefix.

    Uses trl's ``extract_prompt`` (the longest common prefix: characters for text, messages for
    conversations), then, for text, moves a split that falls inside a word back to the last whitespace
    of the prefix (TRL would give ``"the movie was g"`` + ``"reat ."``). The result always satisfies
    ``prompt + chosen == original chosen`` (and the same for rejected); when trl's answer does not
    (it mis-indexes when the very first character differs) the prompt is empty.
    """
    from trl.data_utils import extract_prompt

    out = extract_prompt({"chosen": chosen, "rejected": rejected})
    prompt, c, r = out["prompt"], out["chosen"], out["rejected"]
    if prompt + c != chosen or prompt + r != rejected:
        prompt, c, r = chosen[:0], chosen, rejected
    text = isinstance(chosen, str)
    if text and prompt and not prompt[-1].isspace() and not (c[:1].isspace() and r[:1].isspace()):
        cut = max(prompt.rfind(" "), prompt.rfind("\n"), prompt.rfind("\t"))
        k = cut if cut >= 0 else 0
        prompt, c, r = chosen[:k], chosen[k:], rejected[k:]
    if isinstance(prompt, str) and not prompt.strip():
        prompt = ""
    return prompt, c, r


def normalize_pair(row: Mapping[str, Any]) -> dict[str, Any]:
    """A validated row as ``{"prompt", "chosen", "rejected"}`` (+ ``margin``), the prompt made explicit.

    Implicit-prompt rows go through :func:`split_implicit_prompt`; so do rows whose ``prompt`` is text while
    the responses are full conversations (trl's ``maybe_extract_prompt`` rule).
    """
    chosen, rejected, prompt = row["chosen"], row["rejected"], row.get("prompt")
    explicit = prompt is not None and is_conversational_value(prompt) == is_conversational_value(chosen)
    if not explicit:
        prompt, chosen, rejected = split_implicit_prompt(chosen, rejected)
    out = {"prompt": prompt, "chosen": chosen, "rejected": rejected}
    if row.get("margin") is not None:
        out["margin"] = float(row["margin"])
    return out


@dataclass
class PreferenceRows:
    """Validated, normalised pairs of one source; ``where[i]`` names the origin of ``pairs[i]``."""

    source: str
    pairs: list[dict[str, Any]]
    where: list[str]
    n_read: int
    n_invalid: int
    n_implicit_prompt: int
    conversational: bool
    invalid_examples: list[str]

    def __len__(self) -> int:
        return len(self.pairs)


def load_preference_rows(source: str | Path, *, split: str = "train", skip_invalid: bool = False,
                         keep: Mapping[str, FieldKind] | None = None) -> PreferenceRows:
    """Read and validate a preference source (any :func:`rlhf.data.read_records` source).

    ``keep`` names further optional columns to validate and carry in each pair (e.g. ``{"p_chosen":
    "float"}``). Raises :class:`rlhf.data.DataError` naming file, line and field for a bad row (unless
    ``skip_invalid``, which drops and counts it); mixing text and conversational rows in one source is an error.
    """
    keep = dict(keep or {})
    rows = load_rows(source, fields=PAIR_FIELDS, optional={**OPTIONAL_FIELDS, **keep}, split=split,
                     skip_invalid=skip_invalid, check_row=_check_pair_row)
    pairs, n_implicit = [], 0
    kinds = set()
    for row, where in zip(rows.rows, rows.where):
        pair = normalize_pair(row)
        pair.update({k: row[k] for k in keep if k in row})
        n_implicit += "prompt" not in row or pair["prompt"] != row["prompt"]
        kinds.add(is_conversational_value(pair["chosen"]))
        if len(kinds) > 1:
            raise DataError(f"{where}: this row is {'conversational' if kinds.pop() else 'text'} but earlier rows "
                            "are not; a preference set must be all text or all conversational")
        pairs.append(pair)
    return PreferenceRows(str(source), pairs, rows.where, rows.n_read, rows.n_invalid, n_implicit,
                          conversational=kinds == {True}, invalid_examples=rows.invalid_examples)


# ----------------------------------------------------------------------------- tokenisation
def encode_prompt_response(tokenizer: Any, prompt: Any, response: Any) -> tuple[list[int], list[int]]:
    """``(prompt_ids, response_ids)`` of one prompt/response, response ids ending with EOS.

    Text: each encoded on its own with no special tokens (as :func:`rlhf.data.encode_prompt_completion`
    and generation do). Conversational (``prompt`` a message list; ``response`` a message list or a plain
    string, taken as one assistant message): rendered with trl's ``apply_chat_template`` into prompt text
    (with the generation prompt) and response text, then encoded the same way. This is THE encoding of a
    reward model's input: training (:func:`tokenize_pair`) and scoring (:class:`rlhf.reward_model.RewardModel`)
    both use it.
    """
    if is_conversational_value(prompt):
        from trl.data_utils import apply_chat_template

        if isinstance(response, str):
            response = [{"role": "assistant", "content": response}]
        rendered = apply_chat_template({"prompt": list(prompt), "completion": list(response)}, tokenizer)
        prompt, response = rendered["prompt"], rendered["completion"]
    ids, _, n = encode_prompt_completion(tokenizer, prompt, response)  # the SFT encoding: p + c + EOS
    return ids[:n], ids[n:]


def fit_to_length(prompt_ids: list[int], responses: Sequence[list[int]], max_length: int
                  ) -> tuple[list[int], list[list[int]]]:
    """Cut so that ``len(prompt) + len(response) <= max_length`` for every response: the prompt loses
    tokens from the LEFT first (its end, next to the response, is kept), then each response its tail."""
    longest = max(len(r) for r in responses)
    keep_prompt = max(0, min(len(prompt_ids), max_length - longest))
    prompt_ids = prompt_ids[len(prompt_ids) - keep_prompt:]
    return prompt_ids, [r[: max_length - len(prompt_ids)] for r in responses]


@dataclass
class PreferenceStats:
    """What became of a preference source's rows; reported in logs, metrics and summary.json."""

    source: str
    format: str  # "text" or "conversational"
    rows_read: int = 0
    rows_invalid: int = 0
    implicit_prompt: int = 0
    truncated: int = 0
    dropped_too_long: int = 0
    pairs: int = 0
    tokens: int = 0

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def tokenize_pair(tokenizer: Any, pair: Mapping[str, Any]) -> dict[str, Any]:
    """``{"prompt_ids", "chosen_ids", "rejected_ids"}`` (+ ``margin``, ``p_chosen``) of one normalised pair,
    untruncated."""
    prompt_ids, chosen_ids = encode_prompt_response(tokenizer, pair["prompt"], pair["chosen"])
    prompt_ids_r, rejected_ids = encode_prompt_response(tokenizer, pair["prompt"], pair["rejected"])
    if prompt_ids_r != prompt_ids:  # a chat template that renders the prompt differently per response
        raise DataError("the prompt tokenises differently with the chosen and the rejected response")
    out: dict[str, Any] = {"prompt_ids": prompt_ids, "chosen_ids": chosen_ids, "rejected_ids": rejected_ids}
    for key in PAIR_SCALARS:
        if key in pair:
            out[key] = float(pair[key])
    return out


def build_preference_dataset(source: str | Path | PreferenceRows, tokenizer: Any, *, split: str = "train",
                             max_length: int = 128, truncation: Truncation = "truncate",
                             skip_invalid: bool = False, verbose: bool = True
                             ) -> tuple[list[dict[str, Any]], PreferenceStats]:
    """Load, validate and tokenise preference pairs: ``(examples, stats)`` (see the module docstring).

    ``source`` may also be already loaded :class:`PreferenceRows`. Raises DataError for bad rows (unless
    ``skip_invalid``) and, under ``truncation="error"``, for the first pair longer than ``max_length``.
    """
    if max_length < 2:
        raise DataError(f"max_length must be >= 2, got {max_length}")
    rows = source if isinstance(source, PreferenceRows) else load_preference_rows(source, split=split,
                                                                                    skip_invalid=skip_invalid)
    stats = PreferenceStats(source=rows.source, format="conversational" if rows.conversational else "text",
                            rows_read=rows.n_read, rows_invalid=rows.n_invalid, implicit_prompt=rows.n_implicit_prompt)
    if rows.n_invalid and verbose:
        print(f"warning: {rows.source}: dropped {rows.n_invalid} invalid rows of {rows.n_read}, e.g. "
              + "; ".join(rows.invalid_examples), file=sys.stderr, flush=True)
    examples = []
    for pair, where in zip(rows.pairs, rows.where):
        try:
            ex = tokenize_pair(tokenizer, pair)
        except DataError as e:
            raise DataError(f"{where}: {e}") from None
        p, c, r = ex["prompt_ids"], ex["chosen_ids"], ex["rejected_ids"]
        longest = len(p) + max(len(c), len(r))
        if longest > max_length:
            if truncation == "error":
                raise DataError(f"{where}: {longest} tokens is longer than max_length {max_length} "
                                "(set truncation: truncate or drop, or raise max_length)")
            if truncation == "drop":
                stats.dropped_too_long += 1
                continue
            ex["prompt_ids"], (ex["chosen_ids"], ex["rejected_ids"]) = fit_to_length(p, [c, r], max_length)
            stats.truncated += 1
            if ex["chosen_ids"] == ex["rejected_ids"]:  # the responses differed only beyond max_length
                stats.dropped_too_long += 1
                continue
        examples.append(ex)
        stats.tokens += 2 * len(ex["prompt_ids"]) + len(ex["chosen_ids"]) + len(ex["rejected_ids"])
    stats.pairs = len(examples)
    if (stats.truncated or stats.dropped_too_long) and verbose:
        print(f"note: {rows.source}: {stats.truncated} pairs truncated and {stats.dropped_too_long} dropped at "
              f"max_length {max_length} (truncation: {truncation})", file=sys.stderr, flush=True)
    if not examples:
        raise DataError(f"{rows.source}: no pairs left after truncation at max_length {max_length}")
    return examples, stats


# ----------------------------------------------------------------------------- collation
def pair_sequences(example: Mapping[str, Any], which: Literal["chosen", "rejected"]) -> tuple[list[int], list[int]]:
    """``(input_ids, response_mask)`` of one side of a tokenised pair: prompt ids + response ids, mask 1 on
    the response (EOS included)."""
    p, r = example["prompt_ids"], example[f"{which}_ids"]
    return [*p, *r], [0] * len(p) + [1] * len(r)


@dataclass
class PreferenceCollator:
    """Pads tokenised pairs into ``chosen_*`` and ``rejected_*`` ``[B, T]`` tensors (``input_ids``,
    ``attention_mask``, ``response_mask``), plus ``margin`` / ``p_chosen`` ``[B]`` when the examples have them.

    Both sides are padded to one common width, so a trainer can stack them into one ``[2B, T]`` batch for a
    single forward pass (:func:`concat_pairs`). The padding side is explicit: position ids are always
    derived from the attention mask (:func:`rlhf.sequence.position_ids_from_mask`), so either side gives the
    same log-probs and rewards.
    """

    pad_token_id: int
    padding_side: Literal["left", "right"] = "right"
    pad_to_multiple_of: int | None = None

    def __call__(self, examples: Iterable[Mapping[str, Any]]) -> dict[str, torch.Tensor]:
        examples = list(examples)
        seqs = {w: [pair_sequences(ex, w) for ex in examples] for w in ("chosen", "rejected")}  # type: ignore[arg-type]
        width = max(len(ids) for side in seqs.values() for ids, _ in side)
        if self.pad_to_multiple_of:
            width = math.ceil(width / self.pad_to_multiple_of) * self.pad_to_multiple_of
        out: dict[str, torch.Tensor] = {}
        for w, side in seqs.items():
            ids, masks = [s for s, _ in side], [m for _, m in side]
            out[f"{w}_input_ids"] = self._pad(ids, self.pad_token_id, width)
            out[f"{w}_attention_mask"] = self._pad([[1] * len(s) for s in ids], 0, width)
            out[f"{w}_response_mask"] = self._pad(masks, 0, width)
        for key in PAIR_SCALARS:
            if examples and all(key in ex for ex in examples):
                out[key] = torch.tensor([float(ex[key]) for ex in examples], dtype=torch.float32)
        return out

    def _pad(self, seqs: list[list[int]], value: int, width: int) -> torch.Tensor:
        t = pad_sequences(seqs, value, self.padding_side)
        extra = width - t.shape[1]
        if extra:
            t = torch.nn.functional.pad(t, (extra, 0) if self.padding_side == "left" else (0, extra), value=value)
        return t


def pair_length(example: Mapping[str, Any]) -> int:
    """The padded width a pair needs: prompt + the longer of its two responses."""
    return len(example["prompt_ids"]) + max(len(example["chosen_ids"]), len(example["rejected_ids"]))


def length_grouped_sampler(lengths: Sequence[int], batch_size: int, seed: int, mega_batch_mult: int = 8) -> Any:
    """The :class:`rlhf.engine.EpochSampler` that ``rlhf reward`` draws its batches from (``group_by_length``):
    examples of similar length in the same batch, in the ``"shuffled_batches"`` order (mega-batches of
    ``mega_batch_mult`` batches sorted by length, then the full batches shuffled; the order is a function of
    ``(seed, epoch)`` only, so resume is exact). The order is implemented there; this names it for
    preference pairs.

    Padding is most of the compute when lengths vary (sentiment pairs: mean 17 tokens, batches padded to ~35);
    on the sentiment pairs mega-batches of 8 batches (transformers' ``LengthGroupedSampler`` uses 50) cut
    padded tokens from 1.62x to 1.11x the real ones and keep batches mixed in content.
    """
    from rlhf.engine import EpochSampler

    if len(lengths) == 0 or batch_size < 1 or mega_batch_mult < 1:
        raise ValueError("length_grouped_sampler needs lengths, batch_size >= 1 and mega_batch_mult >= 1")
    return EpochSampler(len(lengths), seed, shuffle=True, lengths=lengths, batch_size=batch_size,
                        length_order="shuffled_batches", mega_batch_mult=mega_batch_mult)


def concat_pairs(batch: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Stack a collated batch into one ``[2B, T]`` batch, chosen rows first: ``input_ids``,
    ``attention_mask``, ``response_mask``. Split the per-row outputs back with ``out.chunk(2)``."""
    return {k: torch.cat([batch[f"chosen_{k}"], batch[f"rejected_{k}"]], dim=0) for k in SEQUENCE_KEYS}


# ----------------------------------------------------------------------------- the `rlhf preferences` command
@dataclass
class PreferencesConfig:
    """``rlhf preferences``: sample completions, score them with a gold judge, label pairs with simulated
    annotators P(a > b) = sigmoid((g(a) - g(b)) / tau)."""

    output_dir: str = option("runs/sentiment/preferences", "directory for train.jsonl, test.jsonl, gold_eval.jsonl "
                             "and stats.json")
    model: str = option("runs/sentiment/sft", "policy that writes the completions (a local dir or hub id)")
    train_prompts: str = option("runs/sentiment/task/sft_train.jsonl", "prompts of the training pairs ('prompt' rows)")
    test_prompts: str = option("runs/sentiment/task/sft_test.jsonl", "prompts of the held-out pairs (disjoint from "
                               "the training prompts)")
    gold_eval_prompts: str | None = option("runs/sentiment/task/rl_prompts_test.jsonl",
                                           "prompts for gold_eval.jsonl: fresh samples with gold scores, for the "
                                           "reward model's gold correlation; null = none")
    max_train_prompts: int = option(0, "use at most this many training prompts (0 = all)")
    max_test_prompts: int = option(0, "use at most this many held-out prompts (0 = all)")
    max_gold_eval_prompts: int = option(0, "use at most this many gold-eval prompts (0 = all)")
    gold_eval_samples_per_prompt: int = option(1, "fresh completions per gold-eval prompt")
    completions_per_prompt: int = option(2, "completions sampled per prompt (>= 2)")
    pairing: Literal["disjoint", "all"] = option("disjoint", "pairs per prompt: disjoint (c1,c2), (c3,c4), ... or all "
                                                 "k(k-1)/2 pairs")
    judge: str = option("rlhf.tasks.sentiment:gold_judge", "gold judge 'module:function', called as "
                        "judge(prompts, responses) -> scores")
    tau: float = option(0.15, "annotator temperature: P(a > b) = sigmoid((g(a) - g(b)) / tau); smaller = less noise")
    seed: int = option(0, "seed of sampling and of the annotators' draws")
    max_new_tokens: int = option(48, "most tokens sampled per completion")
    temperature: float = option(1.0, "sampling temperature")
    top_k: int = option(0, "top-k sampling (0 = off)")
    top_p: float = option(1.0, "nucleus sampling mass (1 = off)")
    batch_size: int = option(128, "prompts per generate() call")

    def __post_init__(self) -> None:
        check(bool(str(self.output_dir).strip()), "output_dir must not be empty")
        check(self.completions_per_prompt >= 2,
              f"completions_per_prompt must be >= 2, got {self.completions_per_prompt}")
        check(self.tau > 0 and math.isfinite(self.tau), f"tau must be > 0, got {self.tau!r}")
        check_positive(self, "max_new_tokens", "batch_size", "gold_eval_samples_per_prompt")
        check_positive(self, "max_train_prompts", "max_test_prompts", "max_gold_eval_prompts", "temperature", "top_k",
                       allow_zero=True)
        check(0.0 < self.top_p <= 1.0, f"top_p must be in (0, 1], got {self.top_p!r}")


def annotator_probability(score_a: float, score_b: float, tau: float) -> float:
    """P(a preferred to b) = sigmoid((g(a) - g(b)) / tau) (Bradley-Terry with reward g / tau), overflow-safe."""
    x = (score_a - score_b) / tau
    return 1.0 / (1.0 + math.exp(-x)) if x >= 0 else math.exp(x) / (1.0 + math.exp(x))


def label_pairs(prompts: Sequence[str], completions: Sequence[Sequence[str]], scores: Sequence[Sequence[float]], *,
                tau: float, rng: random.Random, pairing: Literal["disjoint", "all"] = "disjoint"
                ) -> tuple[list[dict[str, Any]], dict[str, int]]:
    """Preference rows from ``completions[i]`` (k per prompt) and their gold ``scores[i]``.

    Each pair (a, b) is labelled by one draw of a simulated annotator: a is chosen with probability
    :func:`annotator_probability`; ``p_chosen`` is the probability of the label that was drawn. Pairs with
    identical or empty responses are skipped and counted.
    """
    rows, counts = [], {"identical_skipped": 0, "empty_skipped": 0}
    for prompt, comps, gs in zip(prompts, completions, scores):
        k = len(comps)
        idx = [(i, i + 1) for i in range(0, k - 1, 2)] if pairing == "disjoint" else \
            [(i, j) for i in range(k) for j in range(i + 1, k)]
        for i, j in idx:
            a, b, ga, gb = comps[i], comps[j], gs[i], gs[j]
            if not a.strip() or not b.strip():
                counts["empty_skipped"] += 1
                continue
            if a == b:
                counts["identical_skipped"] += 1
                continue
            p = annotator_probability(ga, gb, tau)
            if rng.random() >= p:  # the annotator preferred b
                a, b, ga, gb, p = b, a, gb, ga, 1.0 - p
            rows.append({"prompt": prompt, "chosen": a, "rejected": b, "chosen_score": ga, "rejected_score": gb,
                         "p_chosen": p})
    return rows, counts


def _split_seed(seed: int, split: str) -> int:
    import hashlib

    return int.from_bytes(hashlib.sha256(f"preferences/{seed}/{split}".encode()).digest()[:4], "big")


def _write_jsonl(path: Path, rows: Sequence[Mapping[str, Any]]) -> None:
    import json

    from rl_core.infra.runs import atomic_write_text

    atomic_write_text(path, "".join(json.dumps(r, ensure_ascii=False) + "\n" for r in rows))


def make_preferences(cfg: PreferencesConfig, resume: bool = False) -> dict[str, Any]:
    """Write ``train.jsonl`` / ``test.jsonl`` pairs, ``gold_eval.jsonl`` and ``stats.json``; returns the stats.

    Every file is a function of the config (each split has its own seed stream), so ``--resume`` keeps the
    files already written and makes only the missing ones.
    """
    import json

    from rl_core.infra.runs import write_json
    from rlhf.data import load_rows
    from rlhf.commands.generate import sample_completions
    from rlhf.models import load_causal_lm, load_tokenizer
    from rlhf.scorers import call_scorer, load_function

    out = Path(cfg.output_dir)
    judge = load_function(cfg.judge, "judge")
    # 1. the policy that writes completions (left padding for generation), on a GPU when there is one
    tokenizer = load_tokenizer(cfg.model, padding_side="left")
    model = load_causal_lm(cfg.model, tokenizer)
    if torch.cuda.is_available():
        model = model.to("cuda")
    gen_kw = dict(max_new_tokens=cfg.max_new_tokens, temperature=cfg.temperature, top_k=cfg.top_k, top_p=cfg.top_p,
                  batch_size=cfg.batch_size)

    def read_prompts(source: str, limit: int) -> list[str]:
        rows = load_rows(source, fields={"prompt": "text"})
        prompts = [r["prompt"] for r in rows.rows]
        return prompts[:limit] if limit else prompts

    stats_path = out / "stats.json"
    stats: dict[str, Any] = json.loads(stats_path.read_text()) if resume and stats_path.is_file() else {}
    stats.update(tau=cfg.tau, judge=cfg.judge, model=cfg.model, completions_per_prompt=cfg.completions_per_prompt,
                 pairing=cfg.pairing)
    k = cfg.completions_per_prompt
    splits = [("train", cfg.train_prompts, cfg.max_train_prompts), ("test", cfg.test_prompts, cfg.max_test_prompts)]
    train_prompt_set: set[str] = set()
    for split, source, limit in splits:
        path = out / f"{split}.jsonl"
        prompts = read_prompts(source, limit)
        if split == "train":
            train_prompt_set = set(prompts)
        elif train_prompt_set & set(prompts):
            print(f"note: {len(train_prompt_set & set(prompts))} distinct test prompts also occur among the training "
                  "prompts (the task's prompt grammar repeats short openings)", file=sys.stderr, flush=True)
        if resume and path.is_file() and split in stats:
            print(f"preferences: keeping {path} ({stats[split]['pairs']} pairs)", file=sys.stderr, flush=True)
            continue
        # 2. sample k completions per prompt (one seeded stream per split)
        t0 = time.perf_counter()
        expanded = [p for p in prompts for _ in range(k)]
        texts = sample_completions(model, tokenizer, expanded, seed=_split_seed(cfg.seed, split), **gen_kw)
        # 3. gold scores g(completion), then simulated annotators label the pairs
        gold = call_scorer(judge, expanded, texts, name=f"judge {cfg.judge}")
        comps = [texts[i * k:(i + 1) * k] for i in range(len(prompts))]
        gs = [gold[i * k:(i + 1) * k] for i in range(len(prompts))]
        rng = random.Random(_split_seed(cfg.seed, f"{split}/annotators"))
        rows, counts = label_pairs(prompts, comps, gs, tau=cfg.tau, rng=rng, pairing=cfg.pairing)
        if not rows:
            raise DataError(f"{split}: no usable pairs (all responses empty or identical)")
        _write_jsonl(path, rows)
        ps = [r["p_chosen"] for r in rows]
        stats[split] = {
            "prompts": len(prompts), "samples": len(texts), "pairs": len(rows), **counts,
            "gold_mean": sum(gold) / len(gold),
            "gold_std": math.sqrt(max(sum(g * g for g in gold) / len(gold) - (sum(gold) / len(gold)) ** 2, 0.0)),
            # the ceiling of any reward model on these pairs: E[max(p, 1 - p)] (the Bayes classifier's accuracy)
            "bayes_optimal_accuracy": sum(max(p, 1.0 - p) for p in ps) / len(ps),
            # how often the label agrees with the gold ordering on this draw (the realised ceiling)
            "gold_label_agreement": sum(r["chosen_score"] > r["rejected_score"] for r in rows) / len(rows),
            "gold_ties": sum(r["chosen_score"] == r["rejected_score"] for r in rows),
            "seconds": round(time.perf_counter() - t0, 2),
        }
        print(f"preferences: wrote {len(rows)} {split} pairs to {path} (Bayes-optimal accuracy "
              f"{stats[split]['bayes_optimal_accuracy']:.4f}, {stats[split]['seconds']:.0f}s)",
              file=sys.stderr, flush=True)
        write_json(stats_path, stats)

    # 4. fresh samples with gold scores (not in any pair): the reward model's gold correlation is measured on them
    if cfg.gold_eval_prompts:
        path = out / "gold_eval.jsonl"
        if not (resume and path.is_file() and "gold_eval" in stats):
            prompts = [p for p in read_prompts(cfg.gold_eval_prompts, cfg.max_gold_eval_prompts)
                       for _ in range(cfg.gold_eval_samples_per_prompt)]
            texts = sample_completions(model, tokenizer, prompts, seed=_split_seed(cfg.seed, "gold_eval"), **gen_kw)
            keep = [(p, t) for p, t in zip(prompts, texts) if t.strip()]
            gold = call_scorer(judge, [p for p, _ in keep], [t for _, t in keep], name=f"judge {cfg.judge}")
            _write_jsonl(path, [{"prompt": p, "response": t, "score": g} for (p, t), g in zip(keep, gold)])
            stats["gold_eval"] = {"prompts": len(prompts), "samples": len(keep),
                                  "empty_skipped": len(prompts) - len(keep)}
    write_json(stats_path, stats)
    return stats
