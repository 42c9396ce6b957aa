"""Preference pairs: loading, validation, tokenisation and collation (the library DPO, reward and scoring share).

A *pair* is a prompt and two responses, ``chosen`` preferred to ``rejected``. Accepted row shapes (the same
as TRL's preference formats):

- explicit prompt, text: ``{"prompt": str, "chosen": str, "rejected": str}``;
- explicit prompt, conversational: ``{"prompt": [messages], "chosen": [messages], "rejected": [messages]}``
  (``chosen``/``rejected`` usually one assistant message each);
- implicit prompt: ``{"chosen": ..., "rejected": ...}`` (text or conversational) where both hold the whole
  text/conversation; the shared prefix becomes the prompt, extracted with trl's ``maybe_extract_prompt``.
  For text, a split inside a word (``"... was g" + "reat ."`` vs ``"ood ."``, as TRL's character-level
  prefix gives) is moved back to the last whitespace, so prompt and responses tokenise on their own.

:func:`best_vs_worst` keeps one pair per prompt of a set that labels several pairs of each prompt's responses
(``pair_selection: best_vs_worst`` in ``rlhf dpo``). An optional numeric ``margin`` column is kept (the Bradley-Terry margin of that pair, as in TRL). Rows are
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

The `rlhf preferences` command (:mod:`rlhf.commands.preferences`) builds such pairs for an embedded task.
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import torch

from rlhf.data import (
    DataError,
    FieldKind,
    SourceStats,
    Truncation,
    encode_prompt_completion,
    encode_texts,
    end_completion,
    gc_paused,
    is_conversational_value,
    load_rows,
    pad_sequences,
)
from rlhf.engine import EpochSampler

PAIR_FIELDS: dict[str, FieldKind] = {"chosen": "text_or_messages", "rejected": "text_or_messages"}
OPTIONAL_FIELDS: dict[str, FieldKind] = {"prompt": "text_or_messages", "margin": "float"}
# Per-pair numbers carried from rows to examples to batches ([B] float tensors): the Bradley-Terry margin, and the
# annotator's probability of the drawn label (simulated preferences), which evaluation uses.
PAIR_SCALARS = ("margin", "p_chosen")
PAIR_IDS = frozenset({"prompt_ids", "chosen_ids", "rejected_ids"})  # a tokenised pair's token columns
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
    p = row.get("p_chosen")
    if isinstance(p, (int, float)) and not 0.0 <= p <= 1.0:  # (finiteness and type are load_rows' checks)
        return "p_chosen", f"must be a probability in [0, 1], got {p!r}"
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


@gc_paused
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


# ----------------------------------------------------------------------------- selection
PairSelection = Literal["all", "best_vs_worst"]
GROUP_FIELD = "prompt_id"  # optional column naming the prompt a pair belongs to (rlhf preferences writes it)


def best_vs_worst(rows: PreferenceRows) -> tuple[PreferenceRows, int]:
    """One pair per prompt out of the several labelled pairs of its responses: ``(rows, n_tied)``.

    Each response's score is the share of its comparisons it won (a Borda count over the pairs it appears in);
    the pair kept for a prompt is its top-scoring response as chosen and its bottom-scoring one as rejected,
    the binarisation UltraFeedback's DPO sets use for rated responses (Cui et al. 2023; Tunstall et al. 2023,
    Zephyr). With k responses compared in all k(k-1)/2 pairs by noisy annotators, the winner of most comparisons
    against the loser of most is a far more certain preference than one random pair, and every prompt still
    gives one pair. Pairs group by their ``prompt_id`` column where the rows have one (prompts can repeat in a
    set: the same opening sampled twice is two prompts) and by the prompt itself otherwise. Ties go to the
    response seen first; a prompt whose responses all have the same share (one 3-cycle) gives no pair and is
    counted in ``n_tied``. Per-pair columns (``margin``, ``p_chosen``) describe the original pairs and are dropped.
    """
    # group key -> (its prompt, where its first pair is, {response key: [response, wins, comparisons]})
    groups: dict[str, tuple[Any, str, dict[str, list[Any]]]] = {}
    for pair, where in zip(rows.pairs, rows.where):
        key = json.dumps(pair.get(GROUP_FIELD, pair["prompt"]), sort_keys=True)
        _, _, tallies = groups.setdefault(key, (pair["prompt"], where, {}))
        for side, won in (("chosen", 1), ("rejected", 0)):
            tally = tallies.setdefault(json.dumps(pair[side], sort_keys=True), [pair[side], 0, 0])
            tally[1] += won
            tally[2] += 1
    pairs, where, n_tied = [], [], 0
    for prompt, first, tallies in groups.values():
        share = {r: wins / seen for r, (_, wins, seen) in tallies.items()}  # first-seen order: the tie rule
        best, worst = max(share, key=share.get), min(share, key=share.get)
        if share[best] == share[worst]:
            n_tied += 1
            continue
        pairs.append({"prompt": prompt, "chosen": tallies[best][0], "rejected": tallies[worst][0]})
        where.append(first)
    selected = PreferenceRows(rows.source, pairs, where, rows.n_read, rows.n_invalid, rows.n_implicit_prompt,
                              rows.conversational, rows.invalid_examples)
    return selected, n_tied


def select_pairs(rows: PreferenceRows, selection: PairSelection, verbose: bool = True) -> PreferenceRows:
    """``rows`` as they are (``all``) or :func:`best_vs_worst` (with a note of what it kept)."""
    if selection == "all":
        return rows
    selected, n_tied = best_vs_worst(rows)
    if not selected.pairs:
        raise DataError(f"{rows.source}: pair_selection best_vs_worst left no pairs (every prompt's responses tie)")
    if verbose:
        by = (f"grouped by {GROUP_FIELD}" if any(GROUP_FIELD in p for p in rows.pairs) else
              f"grouped by the prompt text: the rows have no {GROUP_FIELD} column, so a repeated prompt is one group")
        print(f"note: {rows.source}: pair_selection best_vs_worst kept {len(selected)} pairs, one per prompt, of "
              f"{len(rows)} ({n_tied} prompts whose responses all tie dropped; {by})", file=sys.stderr, flush=True)
    return selected


# ----------------------------------------------------------------------------- tokenisation
def encode_prompt_response(tokenizer: Any, prompt: Any, response: Any) -> tuple[list[int], list[int]]:
    """``(prompt_ids, response_ids)`` of one prompt/response, response ids ending with EOS (conversational: with
    the template's end of turn, :mod:`rlhf.chat`).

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
        ids, _, n = encode_prompt_completion(tokenizer, prompt, response, conversational=True)  # ends at end of turn
        return ids[:n], ids[n:]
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
class PreferenceStats(SourceStats):
    """:class:`rlhf.data.SourceStats` of a preference source (``format``: text or conversational): pairs kept and
    rows whose prompt was implicit."""

    implicit_prompt: int = 0
    pairs: int = 0


def tokenize_pair(tokenizer: Any, pair: Mapping[str, Any]) -> dict[str, Any]:
    """``{"prompt_ids", "chosen_ids", "rejected_ids"}`` (+ ``margin``, ``p_chosen``) of one normalised pair,
    untruncated."""
    if is_conversational_value(pair["prompt"]):
        prompt_ids, chosen_ids = encode_prompt_response(tokenizer, pair["prompt"], pair["chosen"])
        prompt_ids_r, rejected_ids = encode_prompt_response(tokenizer, pair["prompt"], pair["rejected"])
        if prompt_ids_r != prompt_ids:  # a chat template that renders the prompt differently per response
            raise DataError("the prompt tokenises differently with the chosen and the rejected response")
        return _pair_example(pair, prompt_ids, chosen_ids, rejected_ids)
    return tokenize_text_pairs(tokenizer, [pair])[0]


def tokenize_text_pairs(tokenizer: Any, pairs: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """:func:`tokenize_pair` of text (not conversational) pairs, their prompts, chosen and rejected responses
    encoded in one tokenizer call (:func:`rlhf.data.encode_texts`, each distinct text once):
    :func:`encode_prompt_response`'s text encoding, the prompt once per pair rather than once per response."""
    n = len(pairs)
    # one call for the three fields: a response is often chosen in one pair and rejected in another
    ids = encode_texts(tokenizer, [p[key] for key in ("prompt", "chosen", "rejected") for p in pairs])
    prompts, chosen, rejected = ids[:n], ids[n:2 * n], ids[2 * n:]
    eos = tokenizer.eos_token_id
    return [_pair_example(pair, p, end_completion(tokenizer, c, eos_token_id=eos),
                          end_completion(tokenizer, r, eos_token_id=eos))
            for pair, p, c, r in zip(pairs, prompts, chosen, rejected)]


def _tokenized_pairs(tokenizer: Any, rows: PreferenceRows) -> Iterator[dict[str, Any]]:
    """:func:`tokenize_pair` of every row: text pairs in three tokenizer calls (:func:`tokenize_text_pairs`),
    conversational ones each through its template, an error naming its row."""
    if not rows.conversational:
        yield from tokenize_text_pairs(tokenizer, rows.pairs)
        return
    for pair, where in zip(rows.pairs, rows.where):
        try:
            yield tokenize_pair(tokenizer, pair)
        except DataError as e:
            raise DataError(f"{where}: {e}") from None


def _pair_example(pair: Mapping[str, Any], prompt_ids: list[int], chosen_ids: list[int],
                  rejected_ids: list[int]) -> dict[str, Any]:
    out: dict[str, Any] = {"prompt_ids": prompt_ids, "chosen_ids": chosen_ids, "rejected_ids": rejected_ids}
    for key in PAIR_SCALARS:
        if key in pair:
            out[key] = float(pair[key])
    return out


@gc_paused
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
    for ex, where in zip(_tokenized_pairs(tokenizer, rows), rows.where):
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


def pair_length(example: Mapping[str, Any], shared_prompt: bool = False) -> int:
    """The padded width a pair needs: prompt + the longer of its two responses as two rows (:func:`concat_pairs`),
    or prompt + chosen + rejected as the one row of :func:`rlhf.sequence.shared_prompt_layout` (``shared_prompt``).
    Batching by length groups by the width of the layout the forward runs: grouped by the two-row width, pairs
    with a long and a short response fill batches whose one-row width is far from even."""
    prompt, chosen, rejected = len(example["prompt_ids"]), len(example["chosen_ids"]), len(example["rejected_ids"])
    return prompt + chosen + rejected if shared_prompt else prompt + max(chosen, rejected)


def pair_widths(examples: Sequence[Mapping[str, Any]], runs_shared_prompt: Callable[[int], bool]) -> list[int]:
    """:func:`pair_length` of each pair in the layout its forward runs: the one-row layout where
    ``runs_shared_prompt(width)`` says the model takes a row as wide as the widest pair's, else two rows."""
    shared = bool(examples) and runs_shared_prompt(max(pair_length(ex, True) for ex in examples))
    return [pair_length(ex, shared) for ex in examples]


def width_order(examples: Sequence[Mapping[str, Any]], runs_shared_prompt: Callable[[int], bool]) -> list[int]:
    """The indices of ``examples`` by their :func:`pair_widths`, narrowest first (stable): batches of pairs taken
    in this order carry almost no padding."""
    widths = pair_widths(examples, runs_shared_prompt)
    return sorted(range(len(examples)), key=widths.__getitem__)


# where one side of a pair is found in a response cover: (index of the covering pair, 0 its chosen / 1 its rejected)
Slot = tuple[int, int]


def response_cover(examples: Sequence[Mapping[str, Any]]) -> tuple[list[dict[str, list[int]]], list[tuple[Slot, Slot]]]:
    """Each distinct ``(prompt_ids, response_ids)`` of the pairs once, two responses to a pair: ``(cover, where)``,
    where ``cover`` holds tokenised pairs and ``where[i]`` the :data:`Slot` of example ``i``'s chosen and of its
    rejected response in it.

    For a pass whose per-response result depends on its prompt and that response alone (a fixed model's
    log-probs or rewards), the cover gives every pair's results from fewer rows. Data labelled as all pairs of K
    responses per prompt (``rlhf preferences --pairing all``, UltraFeedback-style sets) holds each response in
    K-1 pairs: the demo's 12k pairs of 4 responses per prompt hold 7.9k distinct responses in 24k sides. A
    prompt's responses pair up in the order first seen, so pairs whose responses occur nowhere else cover
    themselves, unchanged; an odd one out is paired with itself.
    """
    groups: dict[tuple[int, ...], dict[tuple[int, ...], None]] = {}  # prompt -> its responses, first seen first
    for ex in examples:
        responses = groups.setdefault(tuple(ex["prompt_ids"]), {})
        responses.setdefault(tuple(ex["chosen_ids"]))
        responses.setdefault(tuple(ex["rejected_ids"]))
    cover: list[dict[str, list[int]]] = []
    slot: dict[tuple[tuple[int, ...], tuple[int, ...]], Slot] = {}
    for prompt, responses in groups.items():
        found = list(responses)
        for j in range(0, len(found), 2):
            a, b = found[j], found[min(j + 1, len(found) - 1)]
            slot[prompt, a] = (len(cover), 0)
            slot.setdefault((prompt, b), (len(cover), 1))
            cover.append({"prompt_ids": list(prompt), "chosen_ids": list(a), "rejected_ids": list(b)})
    where = [(slot[tuple(ex["prompt_ids"]), tuple(ex["chosen_ids"])],
              slot[tuple(ex["prompt_ids"]), tuple(ex["rejected_ids"])]) for ex in examples]
    return cover, where


def response_groups(examples: Sequence[Mapping[str, Any]], max_pairs: int) -> list[list[int]]:
    """The indices of the pairs that share a response, together: the connected components of the pairs linked
    by a common ``(prompt_ids, response_ids)``, in order of their first pair, each cut into chunks of at most
    ``max_pairs`` pairs. All pairs of K responses of a prompt form one group; a pair whose responses occur
    nowhere else is a group of its own."""
    if max_pairs < 1:
        raise ValueError(f"max_pairs must be >= 1, got {max_pairs}")
    parent = list(range(len(examples)))

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    first: dict[tuple[tuple[int, ...], tuple[int, ...]], int] = {}  # (prompt, response) -> a pair holding it
    for i, ex in enumerate(examples):
        prompt = tuple(ex["prompt_ids"])
        for side in ("chosen_ids", "rejected_ids"):
            j = first.setdefault((prompt, tuple(ex[side])), i)
            a, b = root(i), root(j)
            if a != b:
                parent[max(a, b)] = min(a, b)  # the earlier pair roots its group
    components: dict[int, list[int]] = {}
    for i in range(len(examples)):
        components.setdefault(root(i), []).append(i)
    return [members[k:k + max_pairs] for members in components.values() for k in range(0, len(members), max_pairs)]


@dataclass
class ResponseCoverCollator:
    """Collates a batch of pair groups (lists of tokenised pairs, :func:`response_groups`) with each distinct
    prompt + response of the batch once: :class:`PreferenceCollator` over the batch's :func:`response_cover`
    rows, plus ``chosen_index`` / ``rejected_index`` ``[P]`` (each pair's place in the rows' outputs flattened
    as ``stack([chosen, rejected], 1).flatten()``: :func:`pair_values`) and the pairs' own scalar columns, every
    one all its pairs have (``margin``, ``p_chosen``, DPO's stored reference log-probs) as ``[P]`` float tensors.
    A batch in which no response recurs is collated as its pairs, without indices. ``grouped`` false: the batch
    is a list of pairs (an evaluation loader's, whose items must stay pairs)."""

    pairs: Callable[[list[Any]], dict[str, torch.Tensor]]  # a PreferenceCollator, or one around it
    grouped: bool = True

    def __call__(self, items: Iterable[Any]) -> dict[str, torch.Tensor]:
        examples = [ex for group in items for ex in group] if self.grouped else list(items)
        cover, where = response_cover(examples)
        if len(cover) == len(examples):
            return self.pairs(examples)
        out = self.pairs(cover)
        out["chosen_index"] = torch.tensor([2 * row + side for (row, side), _ in where])
        out["rejected_index"] = torch.tensor([2 * row + side for _, (row, side) in where])
        for key in examples[0].keys() - PAIR_IDS:
            if all(key in ex for ex in examples):
                out[key] = torch.tensor([float(ex[key]) for ex in examples], dtype=torch.float32)
        return out


def pair_values(chosen: torch.Tensor, rejected: torch.Tensor, batch: Mapping[str, torch.Tensor]
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-pair ``(chosen, rejected)`` values from the per-row values of a batch's rows: the rows' own values,
    or, for a :class:`ResponseCoverCollator` batch, each pair's two gathered from the cover rows."""
    if "chosen_index" not in batch:
        return chosen, rejected
    flat = torch.stack([chosen, rejected], 1).flatten()
    return flat[batch["chosen_index"]], flat[batch["rejected_index"]]


def batch_pairs(batch: Mapping[str, torch.Tensor]) -> int:
    """The number of pairs of a collated batch (a :class:`ResponseCoverCollator` batch has fewer rows)."""
    return len(batch["chosen_index"] if "chosen_index" in batch else batch["chosen_input_ids"])


def pair_loader(run: Any, train_set: list[dict[str, Any]], widths: list[int], collate: Callable[[list[Any]], Any], *,
                group_responses: bool, length_order: Any = "transformers"
                ) -> tuple[torch.utils.data.DataLoader, Callable[[Mapping[str, torch.Tensor]], int] | None]:
    """``(train_dl, count_fn)`` of a pair stage (:meth:`rlhf.engine.Run.dataloader`, shuffled, grouped by
    ``widths`` in ``length_order``): over the pairs (``count_fn`` None), or, with ``group_responses`` where
    responses recur, over groups of the pairs that share them (:func:`response_groups`, at most ``batch_size``
    pairs each), as many groups a batch as make ``batch_size`` pairs on average, collated with each distinct
    response once (:class:`ResponseCoverCollator` around ``collate``). Batches then hold unequal numbers of
    pairs, so a step's loss must be the mean over its pairs: ``count_fn`` (:func:`batch_pairs`) is for
    :func:`accumulate_pairs`. Where group sizes differ widely (large groups
    among single pairs) a batch that draws several large groups holds several times ``batch_size`` pairs: size
    memory for that, or set ``group_responses`` false.

    Ouyang et al. 2022 (InstructGPT) train their reward model on all K(K-1)/2 comparisons of a prompt as one
    batch element: K responses' forward passes instead of K(K-1)/2 pairs', and each response in one gradient
    step per epoch, not K-1.
    """
    bs = run.cfg.batch_size
    groups = response_groups(train_set, bs) if group_responses else []
    if len(groups) in (0, len(train_set)):
        return run.dataloader(train_set, collate, shuffle=True, lengths=widths, length_order=length_order), None
    per_batch = max(1, round(bs * len(groups) / len(train_set)))
    run.print(f"{run.stage}: {len(train_set):,} pairs in {len(groups):,} groups that share responses, {per_batch} "
              "groups a batch: each batch runs its distinct responses once (group_responses)")
    loader = run.dataloader([[train_set[i] for i in g] for g in groups], ResponseCoverCollator(collate),
                            batch_size=per_batch, shuffle=True, lengths=[max(widths[i] for i in g) for g in groups],
                            length_order=length_order)
    return loader, batch_pairs


def accumulate_pairs(run: Any, model: torch.nn.Module, micro_batches: list[Any],
                     loss_fn: Callable[[Any], tuple[torch.Tensor, dict[str, float]]],
                     count_fn: Callable[[Mapping[str, torch.Tensor]], int] | None) -> dict[str, float]:
    """:meth:`rlhf.engine.Run.accumulate` of a pair stage's step, ``loss_fn`` giving each micro-batch's mean loss
    over its pairs. With :func:`pair_loader`'s ``count_fn`` (batches of whole groups, unequal numbers of pairs)
    each mean is taken back to its sum, so the step optimises the mean over all its pairs, on every process."""
    if count_fn is None:
        return run.accumulate(model, micro_batches, loss_fn)

    def summed(batch: Any) -> tuple[torch.Tensor, dict[str, float]]:
        loss, stats = loss_fn(batch)
        return loss * count_fn(batch), stats

    return run.accumulate(model, micro_batches, summed, count_fn=count_fn)


def length_grouped_sampler(lengths: Sequence[int], batch_size: int, seed: int, mega_batch_mult: int = 8) -> EpochSampler:
    """The :class:`rlhf.engine.EpochSampler` that ``rlhf reward`` draws its batches from (``group_by_length``):
    examples of similar length in the same batch, in the ``"shuffled_batches"`` order (mega-batches of
    ``mega_batch_mult`` batches sorted by length, then the full batches shuffled; the order is a function of
    ``(seed, epoch)`` only, so resume is exact). The order is implemented there; this names it for
    preference pairs.

    Padding is most of the compute when lengths vary (sentiment pairs: mean 17 tokens, batches padded to ~35);
    on the sentiment pairs mega-batches of 8 batches (transformers' ``LengthGroupedSampler`` uses 50) cut
    padded tokens from 1.62x to 1.11x the real ones and keep batches mixed in content.
    """
    if len(lengths) == 0 or batch_size < 1 or mega_batch_mult < 1:
        raise ValueError("length_grouped_sampler needs lengths, batch_size >= 1 and mega_batch_mult >= 1")
    return EpochSampler(len(lengths), seed, shuffle=True, lengths=lengths, batch_size=batch_size,
                        length_order="shuffled_batches", mega_batch_mult=mega_batch_mult)


def concat_pairs(batch: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Stack a collated batch into one ``[2B, T]`` batch, chosen rows first: ``input_ids``,
    ``attention_mask``, ``response_mask``. Split the per-row outputs back with ``out.chunk(2)``."""
    return {k: torch.cat([batch[f"chosen_{k}"], batch[f"rejected_{k}"]], dim=0) for k in SEQUENCE_KEYS}
