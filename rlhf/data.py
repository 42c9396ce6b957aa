"""Data sets for the LM stages: sources, formats, row validation, tokenisation with explicit truncation, collators.

Sources (:func:`read_records`): a local ``.jsonl`` / ``.json`` / ``.csv`` / ``.parquet`` / ``.arrow`` file, a
``datasets.save_to_disk`` directory (a ``Dataset`` or a ``DatasetDict`` with ``split``), or a hub data set
name with ``split`` (``datasets.load_dataset``). CSV, Parquet, Arrow, ``save_to_disk`` and hub data go
through ``datasets``; JSON and JSON Lines are parsed here, line by line, because Arrow's JSON reader can
neither say which line of a file is malformed nor skip it (``skip_invalid``), and a bad row must be named.

Validation (:func:`load_rows`, :func:`validate_field`) is generic over the fields a format needs, so every
stage reuses it: SFT asks for ``prompt``/``completion`` (or ``text``, or ``messages``); preference data asks
for ``prompt``/``chosen``/``rejected``, or ``chosen``/``rejected`` with an implicit prompt::

    rows = load_rows("prefs.jsonl", fields={"chosen": "text_or_messages", "rejected": "text_or_messages"},
                     optional={"prompt": "text_or_messages"}, skip_invalid=cfg.skip_invalid)
    for row, where in zip(rows.rows, rows.where): ...        # where = "prefs.jsonl line 7"

A bad row (missing, empty or wrongly typed field, malformed JSON) is a :class:`DataError` naming the file,
the row (1-based line for JSON Lines, 1-based row otherwise) and the field; with ``skip_invalid`` the row is
dropped and counted (``Rows.n_invalid``).

Formats (:func:`build_lm_dataset`), detected from the keys when ``format="auto"``:

- ``prompt_completion``: ``{"prompt", "completion"}`` strings (or message lists, rendered with trl's
  ``apply_chat_template``); the loss is on the completion tokens (and the EOS appended to them) only,
  unless ``completion_only_loss=False``. Prompt and completion are tokenised separately and concatenated,
  so the boundary is exact and equals generation's (prompt ids, then sampled ids).
- ``text``: ``{"text"}``; the loss is on every token (the first has no context and is never predicted).
- ``messages``: ``{"messages": [{"role", "content"}, ...]}`` rendered with the tokenizer's chat template;
  the loss is on the assistant turns only (the tokens each assistant message adds to the rendering,
  end-of-turn tokens included), found by rendering each conversation prefix and mapping character spans
  to tokens with the fast tokenizer's offsets, so any template works without ``{% generation %}`` markers.

No special tokens are added when encoding (the task tokenizer adds none, and :mod:`rlhf.rollout` encodes
prompts the same way); EOS is appended to every completion and text.

Truncation (``max_length`` tokens, ``truncation``): ``error`` stops on the first over-long example,
``drop`` drops it, ``truncate`` cuts it on the right (the completion's tail). An example whose prompt
leaves no room for a single completion/assistant token is never kept with an empty target: it is an
error under ``error`` and dropped otherwise. :class:`DataStats` counts what was truncated and dropped.

Examples are dicts ``{"input_ids": [int], "response_mask": [int]}``; :class:`LMCollator` pads them to
``[B, T]`` tensors ``input_ids``, ``attention_mask``, ``response_mask`` on an explicit side. The masks are
consumed by :mod:`rlhf.sequence` (the one place of the logits/labels shift).
"""

from __future__ import annotations

import functools
import gc
import json
import math
import sys
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import torch

from rl_core.infra.config import UserError
from rlhf.chat import end_at_last_stop, stop_token_ids

FieldKind = Literal["text", "messages", "text_or_messages", "int", "float", "bool", "any"]
Format = Literal["auto", "prompt_completion", "text", "messages"]
Truncation = Literal["error", "drop", "truncate"]
ROLES = ("system", "user", "assistant", "tool")
MAX_EXAMPLES_SHOWN = 3


class DataError(UserError):
    """A data file or row is unusable; the message names the file, the row and the field."""


# ----------------------------------------------------------------------------- reading sources
@dataclass
class Record:
    """One raw row of a source: where it is (``"f.jsonl line 3"``), and its dict or the reason it has none."""

    where: str
    value: dict[str, Any] | None
    error: str | None = None


def gc_paused(fn: Callable[..., Any]) -> Callable[..., Any]:
    """``fn`` with Python's cyclic garbage collector paused while it runs (back on after, if it was on). Why: a
    data set is hundreds of thousands of small lists and dicts and none of them is garbage, yet creating them
    sets off the collector's full passes over every object alive, each longer than the last: a third to half of
    loading and tokenising the demo's 48k SFT examples. Reference counting still frees everything as usual."""

    @functools.wraps(fn)
    def run(*args: Any, **kwargs: Any) -> Any:
        was_on = gc.isenabled()
        gc.disable()
        try:
            return fn(*args, **kwargs)
        finally:
            if was_on:
                gc.enable()

    return run


@gc_paused
def read_records(source: str | Path, split: str = "train") -> list[Record]:
    """Every row of ``source`` as a :class:`Record` (see the module docstring for what a source may be).

    Raises DataError for a source that cannot be opened at all (missing file, unknown split, a CSV or
    Parquet file that does not parse); a malformed single JSON line is a Record with ``error`` set.
    """
    src = str(source)
    p = Path(src).expanduser()
    if p.is_dir():
        return _records_from_disk(p, split)
    if p.is_file():
        ext = p.suffix.lower()
        if ext in (".jsonl", ".ndjson"):
            return _records_from_jsonl(p)
        if ext == ".json":
            return _records_from_json(p)
        if ext in (".csv", ".tsv", ".parquet", ".arrow"):
            return _records_from_builder(p, ext)
        raise DataError(f"{p}: unsupported data file type '{ext}' (use .jsonl, .json, .csv, .parquet, .arrow or "
                        "a save_to_disk directory)")
    if src.startswith((".", "/", "~")) or Path(src).suffix.lower() in (".jsonl", ".json", ".csv", ".parquet"):
        raise DataError(f"{src}: no such data file or directory")
    return _records_from_hub(src, split)


def _records_from_jsonl(p: Path) -> list[Record]:
    out = []
    try:
        text = p.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise DataError(f"{p}: not UTF-8 text ({e.reason} at byte {e.start})") from None
    # JSON Lines are separated by newlines only (str.splitlines would also cut at U+2028, U+0085, form feeds...,
    # which may stand unescaped inside a JSON string); read_text already turned \r\n into \n
    for i, line in enumerate(text.split("\n"), start=1):
        if not line.strip():
            continue
        where = f"{p} line {i}"
        try:
            value = json.loads(line)
        except json.JSONDecodeError as e:
            out.append(Record(where, None, f"malformed JSON ({e.msg} at column {e.colno})"))
            continue
        if not isinstance(value, dict):
            out.append(Record(where, None, f"expected a JSON object, got {type(value).__name__}"))
            continue
        out.append(Record(where, value))
    return out


def _records_from_json(p: Path) -> list[Record]:
    try:
        text = p.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise DataError(f"{p}: not UTF-8 text ({e.reason} at byte {e.start})") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        if e.msg == "Extra data":  # several JSON values: JSON Lines with a .json name (datasets accepts it too)
            return _records_from_jsonl(p)
        raise DataError(f"{p} line {e.lineno}: malformed JSON ({e.msg} at column {e.colno})") from None
    if isinstance(data, dict):  # {"data": [...]} style: the one list-valued key holds the rows
        lists = [k for k, v in data.items() if isinstance(v, list)]
        if len(lists) != 1:
            raise DataError(f"{p}: expected a JSON list of objects (or an object with one list of them)")
        data = data[lists[0]]
    if not isinstance(data, list):
        raise DataError(f"{p}: expected a JSON list of objects, got {type(data).__name__}")
    return [Record(f"{p} row {i}", v) if isinstance(v, dict)
            else Record(f"{p} row {i}", None, f"expected a JSON object, got {type(v).__name__}")
            for i, v in enumerate(data, start=1)]


def _records_from_dataset(ds: Any, label: str) -> list[Record]:
    return [Record(f"{label} row {i}", dict(row)) for i, row in enumerate(ds, start=1)]


def _records_from_builder(p: Path, ext: str) -> list[Record]:
    import datasets

    builder = {".csv": "csv", ".tsv": "csv", ".parquet": "parquet", ".arrow": "arrow"}[ext]
    kwargs = {"delimiter": "\t"} if ext == ".tsv" else {}
    try:
        with _quiet_datasets():
            ds = datasets.load_dataset(builder, data_files=str(p), split="train", **kwargs)
    except Exception as e:  # pandas/arrow parse errors have many types; all mean "this file does not parse"
        raise DataError(f"{p}: could not be read as {builder} ({type(e).__name__}: {_first_line(e)})") from None
    return _records_from_dataset(ds, str(p))


def _records_from_disk(p: Path, split: str) -> list[Record]:
    import datasets

    if not ((p / "dataset_info.json").exists() or (p / "dataset_dict.json").exists() or (p / "state.json").exists()):
        raise DataError(f"{p}: a directory, but not a datasets.save_to_disk directory")
    try:
        ds = datasets.load_from_disk(str(p))
    except Exception as e:
        raise DataError(f"{p}: could not be loaded with datasets.load_from_disk ({_first_line(e)})") from None
    if isinstance(ds, datasets.DatasetDict):
        if split not in ds:
            raise DataError(f"{p}: no split '{split}' (splits: {', '.join(ds)})")
        return _records_from_dataset(ds[split], f"{p}[{split}]")
    return _records_from_dataset(ds, str(p))


def _records_from_hub(name: str, split: str) -> list[Record]:
    import datasets

    try:
        with _quiet_datasets():
            ds = datasets.load_dataset(name, split=split)
    except Exception as e:  # offline, unknown name, unknown split
        raise DataError(f"{name}: not a local file or directory, and not loadable as a hub data set "
                        f"({type(e).__name__}: {_first_line(e)})") from None
    return _records_from_dataset(ds, f"{name}[{split}]")


class _quiet_datasets:
    """Silence datasets' progress bars while loading small files."""

    def __enter__(self) -> None:
        import datasets

        self._was = datasets.utils.logging.is_progress_bar_enabled()
        datasets.utils.logging.disable_progress_bar()

    def __exit__(self, *exc: Any) -> None:
        import datasets

        if self._was:
            datasets.utils.logging.enable_progress_bar()


def _first_line(e: BaseException) -> str:
    s = str(e).strip()
    return s.splitlines()[0] if s else "no detail"


# ----------------------------------------------------------------------------- validation
def validate_field(value: Any, kind: FieldKind) -> str | None:
    """Why ``value`` is not a valid field of ``kind``, or None when it is.

    ``text``: a non-empty (not all-whitespace) string. ``messages``: a non-empty list of
    ``{"role": one of ROLES, "content": str}``. ``text_or_messages``: either. ``int``/``float``/``bool``:
    that type (bool is not an int here). ``any``: present and not null.
    """
    if value is None:
        return "is missing (null)"
    if kind == "any":
        return None
    if kind == "text":
        if not isinstance(value, str):
            return f"must be a string, got {_type_name(value)} ({_short(value)})"
        return None if value.strip() else "is empty"
    if kind == "messages":
        if not isinstance(value, list):
            return f"must be a list of messages, got {_type_name(value)} ({_short(value)})"
        if not value:
            return "is empty (no messages)"
        for j, m in enumerate(value):
            if not isinstance(m, dict) or "role" not in m or "content" not in m:
                return f"message {j + 1} must be an object with 'role' and 'content', got {_short(m)}"
            if m["role"] not in ROLES:
                return f"message {j + 1} has role {m['role']!r}; expected one of {', '.join(ROLES)}"
            if not isinstance(m["content"], str):
                return f"message {j + 1} content must be a string, got {_type_name(m['content'])}"
        return None
    if kind == "text_or_messages":
        if isinstance(value, list):
            return validate_field(value, "messages")
        return validate_field(value, "text")
    if kind == "bool":
        return None if isinstance(value, bool) else f"must be true or false, got {_type_name(value)}"
    if kind == "int":
        ok = isinstance(value, int) and not isinstance(value, bool)
        return None if ok else f"must be an integer, got {_type_name(value)} ({_short(value)})"
    if kind == "float":
        ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
        return None if ok else f"must be a finite number, got {_type_name(value)} ({_short(value)})"
    raise ValueError(f"unknown field kind {kind!r}")


def _type_name(v: Any) -> str:
    return {str: "string", int: "integer", float: "number", bool: "boolean", list: "list", dict: "object"}.get(
        type(v), type(v).__name__)


def _short(v: Any, n: int = 40) -> str:
    s = repr(v)
    return s if len(s) <= n else s[: n - 3] + "..."


@dataclass
class Rows:
    """Validated rows of one source: ``rows[i]`` holds the requested fields, ``where[i]`` names its origin."""

    source: str
    rows: list[dict[str, Any]]
    where: list[str]
    n_read: int
    n_invalid: int
    invalid_examples: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.rows)

    def to_dataset(self) -> Any:
        """The rows as a ``datasets.Dataset`` (for stages that want ``map``/``filter``)."""
        import datasets

        return datasets.Dataset.from_list(self.rows)


@gc_paused
def load_rows(source: str | Path, *, fields: Mapping[str, FieldKind], optional: Mapping[str, FieldKind] | None = None,
              split: str = "train", skip_invalid: bool = False,
              check_row: Callable[[dict[str, Any]], tuple[str, str] | None] | None = None,
              records: list[Record] | None = None) -> Rows:
    """Read ``source`` and validate each row: every ``fields`` key must be present and valid, every
    ``optional`` key valid when present (null counts as absent). ``check_row(row)`` may add a cross-field
    rule, returning ``(field, problem)`` or None. Only the named fields are kept.

    A bad row raises DataError("<file> line 3: field 'completion' is empty"), or with ``skip_invalid`` is
    dropped and counted. A source with no valid row is always an error.
    """
    optional = dict(optional or {})
    recs = read_records(source, split) if records is None else records
    kept, where, invalid = [], [], []
    for rec in recs:
        problem = _row_problem(rec, fields, optional, check_row)
        if problem is None:
            assert rec.value is not None
            kept.append({k: rec.value[k] for k in (*fields, *optional) if rec.value.get(k) is not None})
            where.append(rec.where)
            continue
        if not skip_invalid:
            raise DataError(f"{problem} (set skip_invalid: true to drop such rows)")
        invalid.append(problem)
    if not kept:
        detail = f"; e.g. {invalid[0]}" if invalid else ""
        raise DataError(f"{source}: no valid rows (read {len(recs)}, invalid {len(invalid)}){detail}")
    return Rows(str(source), kept, where, n_read=len(recs), n_invalid=len(invalid),
                invalid_examples=invalid[:MAX_EXAMPLES_SHOWN])


def _row_problem(rec: Record, fields: Mapping[str, FieldKind], optional: Mapping[str, FieldKind],
                 check_row: Callable[[dict[str, Any]], tuple[str, str] | None] | None) -> str | None:
    if rec.value is None:
        return f"{rec.where}: {rec.error}"
    row = rec.value
    for name, kind in fields.items():
        if name not in row:
            # keys are the data's: control characters escaped, so the message stays one line
            have = ", ".join(sorted("".join(c if c.isprintable() else repr(c)[1:-1] for c in str(k)) for k in row)) \
                or "none"
            return f"{rec.where}: field '{name}' is missing (fields present: {have})"
        why = validate_field(row[name], kind)
        if why:
            return f"{rec.where}: field '{name}' {why}"
    for name, kind in optional.items():
        if row.get(name) is not None:
            why = validate_field(row[name], kind)
            if why:
                return f"{rec.where}: field '{name}' {why}"
    if check_row is not None:
        bad = check_row(row)
        if bad:
            return f"{rec.where}: field '{bad[0]}' {bad[1]}"
    return None


# ----------------------------------------------------------------------------- formats
def is_conversational_value(value: Any) -> bool:
    """A list of ``{"role", "content"}`` dicts (trl's notion of conversational, for one field)."""
    return isinstance(value, list) and bool(value) and isinstance(value[0], dict) and "role" in value[0]


def detect_format(records: Sequence[Record], source: str) -> str:
    """``messages``, ``prompt_completion`` or ``text`` from the keys of the first readable row."""
    for rec in records:
        if rec.value is None:
            continue
        keys = set(rec.value)
        if "messages" in keys:
            return "messages"
        if "prompt" in keys and "completion" in keys:
            return "prompt_completion"
        if "text" in keys:
            return "text"
        raise DataError(f"{rec.where}: cannot tell the data format from the fields {sorted(keys)}; expected "
                        "'prompt' and 'completion', 'text', or 'messages' (or set format explicitly)")
    bad = next((rec for rec in records if rec.error), None)  # name the first unreadable row, if there is one
    raise DataError(f"{bad.where}: {bad.error} (and no row is readable)" if bad else f"{source}: no rows (empty)")


def format_fields(fmt: str) -> dict[str, FieldKind]:
    """The required fields of an LM format."""
    return {"prompt_completion": {"prompt": "text_or_messages", "completion": "text_or_messages"},
            "text": {"text": "text"}, "messages": {"messages": "messages"}}[fmt]  # type: ignore[return-value]


def _check_prompt_completion(row: dict[str, Any]) -> tuple[str, str] | None:
    if is_conversational_value(row["prompt"]) != is_conversational_value(row["completion"]):
        return "completion", "must be of the same kind as 'prompt' (both strings or both message lists)"
    return None


def _check_messages(row: dict[str, Any]) -> tuple[str, str] | None:
    if not any(m["role"] == "assistant" for m in row["messages"]):
        return "messages", "has no assistant message (nothing to train on)"
    return None


# ----------------------------------------------------------------------------- tokenisation
@dataclass
class SourceStats:
    """What became of a data source's rows (SFT examples, preference pairs); in metrics and summary.json."""

    source: str
    format: str
    rows_read: int = 0
    rows_invalid: int = 0
    truncated: int = 0
    dropped_too_long: int = 0
    tokens: int = 0

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class DataStats(SourceStats):
    """:class:`SourceStats` of an LM data set: examples kept and their loss tokens."""

    examples: int = 0
    loss_tokens: int = 0


def encode_texts(tokenizer: Any, texts: Sequence[str]) -> list[list[int]]:
    """Token ids of each text with no special tokens added (the one encoding used for prompts, completions,
    texts, and by :mod:`rlhf.commands.generate`), in one tokenizer call: a fast tokenizer encodes a batch in
    Rust, where a call per text spends most of its time in transformers' Python wrapper (48k SFT examples:
    4.1 s as 96k calls, 1.8 s as one)."""
    if not texts:
        return []
    # each distinct text once: data sets repeat them (a prompt per completion, a response in several pairs: the
    # demo's 12k preference pairs hold 36k texts, 10k of them distinct); every text still gets its own list
    unique = list(dict.fromkeys(texts))
    rust = _rust_encoder(tokenizer)
    if rust is not None:
        ids = [encoding.ids for encoding in rust(unique, add_special_tokens=False)]
    else:
        # only the ids: transformers converts every field it returns from Rust (attention mask and token types
        # too: a fifth of the call); a fast tokenizer's rows are fresh lists already, not copied
        encoded = tokenizer(unique, add_special_tokens=False, return_attention_mask=False,
                            return_token_type_ids=False)["input_ids"]
        ids = [row if type(row) is list else list(row) for row in encoded]
    if len(unique) == len(texts):
        return ids
    by_text = dict(zip(unique, ids))
    return [list(by_text[text]) for text in texts]


def _rust_encoder(tokenizer: Any) -> Callable[..., list[Any]] | None:
    """The Rust ``encode_batch`` that transformers' own call of a fast tokenizer makes, set up as that call sets
    it up (no truncation or padding, its ``split_special_tokens``), for a tokenizer whose call is transformers'
    unchanged (a subclass that overrides it, or a seq2seq tokenizer's input/target modes, takes the full call);
    ``encode_batch_fast`` where the installed ``tokenizers`` has it (the same ids, no character offsets). Why:
    transformers turns each Rust encoding into a dict of lists in Python, over half of the call's time for
    short texts (36k preference texts of the demo: 0.6-1.0 s, this 0.25-0.45)."""
    try:
        from transformers.tokenization_utils_base import PaddingStrategy, PreTrainedTokenizerBase, TruncationStrategy
        from transformers.tokenization_utils_tokenizers import TokenizersBackend
    except ImportError:  # another transformers layout: its own call
        return None
    cls = type(tokenizer)
    if not isinstance(tokenizer, TokenizersBackend) or cls.__call__ is not PreTrainedTokenizerBase.__call__ \
            or cls._encode_plus is not TokenizersBackend._encode_plus or hasattr(tokenizer, "_switch_to_input_mode"):
        return None
    backend = tokenizer.backend_tokenizer
    tokenizer.set_truncation_and_padding(padding_strategy=PaddingStrategy.DO_NOT_PAD,
                                         truncation_strategy=TruncationStrategy.DO_NOT_TRUNCATE, max_length=None,
                                         stride=0, pad_to_multiple_of=None, padding_side=None)
    if backend.encode_special_tokens != tokenizer.split_special_tokens:
        backend.encode_special_tokens = tokenizer.split_special_tokens
    return getattr(backend, "encode_batch_fast", backend.encode_batch)


def encode_text(tokenizer: Any, text: str) -> list[int]:
    """:func:`encode_texts` of one text."""
    return encode_texts(tokenizer, [text])[0]


def _with_eos(ids: list[int], eos: int) -> list[int]:
    return ids if ids and ids[-1] == eos else [*ids, eos]


def encode_prompt_completion(tokenizer: Any, prompt: str, completion: str, *, completion_only_loss: bool = True,
                             conversational: bool = False) -> tuple[list[int], list[int], int]:
    """``(input_ids, response_mask, prompt_length)`` for one pair: prompt ids + completion ids + EOS.

    ``conversational``: the texts are a chat template's rendering, and the completion ends at its last end of
    turn instead (:func:`rlhf.chat.end_at_last_stop`: no EOS appended after the template's own, as TRL; EOS
    only when the template writes no stop token at all)."""
    return join_prompt_completion(tokenizer, encode_text(tokenizer, prompt), encode_text(tokenizer, completion),
                                  completion_only_loss=completion_only_loss, conversational=conversational)


def end_completion(tokenizer: Any, c: list[int], *, conversational: bool = False,
                   eos_token_id: int | None = None) -> list[int]:
    """A completion's ids as trained on: text ends with EOS; a chat template's rendering ends at its last end of
    turn (EOS only when the template writes no stop token). ``eos_token_id``: the tokenizer's, from a caller
    that ends many completions (a tokenizer's attribute lookup costs more than the rest of this call)."""
    c = end_at_last_stop(c, tokenizer) if conversational else c
    if not conversational or not c or c[-1] not in stop_token_ids(tokenizer):
        c = _with_eos(c, tokenizer.eos_token_id if eos_token_id is None else eos_token_id)
    return c


def join_prompt_completion(tokenizer: Any, p: list[int], c: list[int], *, completion_only_loss: bool = True,
                           conversational: bool = False, eos_token_id: int | None = None
                           ) -> tuple[list[int], list[int], int]:
    """:func:`encode_prompt_completion` from the prompt's and the completion's ids (:func:`encode_text` of
    each), for callers that encode many texts in one call (:func:`encode_texts`; ``eos_token_id`` as in
    :func:`end_completion`)."""
    c = end_completion(tokenizer, c, conversational=conversational, eos_token_id=eos_token_id)
    mask = ([0] * len(p) if completion_only_loss else [1] * len(p)) + [1] * len(c)
    return p + c, mask, len(p)


def encode_messages(tokenizer: Any, messages: list[dict[str, str]], *,
                    assistant_only_loss: bool = True) -> tuple[list[int], list[int], int]:
    """``(input_ids, response_mask, first_assistant_token)`` of a chat: mask 1 on the assistant turns' tokens
    (on every token when ``assistant_only_loss`` is False).

    The span of assistant message ``i`` is the text that rendering ``messages[:i+1]`` adds to rendering
    ``messages[:i]`` with the generation prompt (the "assistant :" header belongs to the prompt side).
    Character spans become token positions via the fast tokenizer's offsets.
    """
    if not getattr(tokenizer, "chat_template", None):
        raise DataError("messages data needs a tokenizer with a chat template (tokenizer.chat_template is unset)")

    def render(msgs: list[dict[str, str]], gen: bool) -> str:
        if not msgs:
            return ""
        return tokenizer.apply_chat_template(msgs, tokenize=False, add_generation_prompt=gen)

    full = render(messages, False)
    spans = []
    for i, m in enumerate(messages):
        if m["role"] != "assistant":
            continue
        start_text, end_text = render(messages[:i], True), render(messages[: i + 1], False)
        if not (end_text.startswith(start_text) and full.startswith(end_text)):
            raise DataError("the chat template does not render conversation prefixes as prefixes of the whole "
                            "conversation; assistant tokens cannot be located")
        spans.append((len(start_text), len(end_text)))
    enc = tokenizer(full, add_special_tokens=False, return_offsets_mapping=True)
    ids, offsets = list(enc["input_ids"]), enc["offset_mapping"]
    # A token is an assistant token when its characters lie inside an assistant span (spaces a
    # template puts before a token are outside the token's offsets, so they cannot straddle a span).
    assistant = [int(any(s <= a and b <= e and b > a for s, e in spans)) for a, b in offsets]
    first = next((i for i, m in enumerate(assistant) if m), len(ids))
    return ids, (assistant if assistant_only_loss else [1] * len(ids)), first


UNKNOWN_SHARE_WARNING = 0.05  # more unknown tokens than this share of a data set's tokens: a warning


def warn_unknown_tokens(tokenizer: Any, sequences: Sequence[Sequence[int]], source: str) -> float:
    """Warn (stderr) when more than :data:`UNKNOWN_SHARE_WARNING` of the tokens are the tokenizer's unknown
    token: the data is in a script or alphabet the tokenizer does not cover, and training on it would learn
    ``<unk>``. Returns the share."""
    unk = getattr(tokenizer, "unk_token_id", None)
    total = sum(len(s) for s in sequences)
    if unk is None or not total:
        return 0.0
    share = sum(list(s).count(unk) for s in sequences) / total
    if share > UNKNOWN_SHARE_WARNING:
        print(f"warning: {source}: {share:.0%} of the tokens are unknown to the tokenizer "
              f"({tokenizer.unk_token}); is it the tokenizer this data was meant for?", file=sys.stderr, flush=True)
    return share


def _check_renders(row: dict[str, Any], where: str, fmt: str, conversational: bool, tokenizer: Any) -> None:
    """DataError naming the row when it is not of the file's kind (text or chat, as the first row) or the
    tokenizer's chat template refuses it."""
    if fmt == "prompt_completion" and is_conversational_value(row["prompt"]) != conversational:
        kinds = ("a message list", "a string")
        raise DataError(f"{where}: field 'prompt' is {kinds[conversational]} but the first row's is "
                        f"{kinds[not conversational]}; a data file is all text or all chat")
    if fmt == "messages" or conversational:
        msgs = row["messages"] if fmt == "messages" else [*row["prompt"], *row["completion"]]
        if not getattr(tokenizer, "chat_template", None):
            return  # encode_messages says so, once
        try:
            tokenizer.apply_chat_template(msgs, tokenize=False)
        except Exception as e:  # noqa: BLE001 -- jinja's TemplateError, or whatever the template raises
            first = str(e).splitlines()[0] if str(e) else type(e).__name__
            raise DataError(f"{where}: the chat template refuses this conversation ({first})") from None


@gc_paused
def build_lm_dataset(source: str | Path, tokenizer: Any, *, split: str = "train", format: Format = "auto",
                     max_length: int = 128, truncation: Truncation = "truncate", completion_only_loss: bool = True,
                     skip_invalid: bool = False) -> tuple[list[dict[str, list[int]]], DataStats]:
    """Load, validate and tokenise an LM data set: ``(examples, stats)``.

    Examples are ``{"input_ids", "response_mask"}`` lists (see the module docstring for formats, masks
    and truncation). Raises DataError for bad rows (unless ``skip_invalid``) and, under
    ``truncation="error"``, for the first example longer than ``max_length``.
    """
    if max_length < 2:
        raise DataError(f"max_length must be >= 2, got {max_length}")
    records = read_records(source, split)
    fmt = detect_format(records, str(source)) if format == "auto" else format
    check = {"prompt_completion": _check_prompt_completion, "messages": _check_messages}.get(fmt)
    rows = load_rows(source, fields=format_fields(fmt), skip_invalid=skip_invalid, check_row=check, records=records)
    stats = DataStats(source=str(source), format=fmt, rows_read=rows.n_read, rows_invalid=rows.n_invalid)
    if rows.n_invalid:
        print(f"warning: {source}: dropped {rows.n_invalid} invalid rows of {rows.n_read}, e.g. "
              + "; ".join(rows.invalid_examples), file=sys.stderr, flush=True)
    conversational_pc = fmt == "prompt_completion" and is_conversational_value(rows.rows[0]["prompt"])
    if conversational_pc:
        from trl.data_utils import apply_chat_template  # heavy import: only for chat-formatted pairs

    # every row rendered once before any is encoded: a row of the other kind, or one the chat template refuses
    # (roles out of order, a missing system message...), is named here rather than failing deep in the loop
    for row, where in zip(rows.rows, rows.where):
        _check_renders(row, where, fmt, conversational_pc, tokenizer)
    # the texts of every row encoded in one call each (encode_texts), then joined row by row
    if fmt == "prompt_completion":
        pairs = [(row["prompt"], row["completion"]) for row in rows.rows]
        if conversational_pc:
            rendered = [apply_chat_template({"prompt": p, "completion": c}, tokenizer) for p, c in pairs]
            pairs = [(r["prompt"], r["completion"]) for r in rendered]
        prompt_ids = encode_texts(tokenizer, [p for p, _ in pairs])
        completion_ids = encode_texts(tokenizer, [c for _, c in pairs])
    elif fmt == "text":
        text_ids = encode_texts(tokenizer, [row["text"] for row in rows.rows])
    examples = []
    eos = tokenizer.eos_token_id
    for i, (row, where) in enumerate(zip(rows.rows, rows.where)):
        if fmt == "prompt_completion":
            ids, mask, first = join_prompt_completion(tokenizer, prompt_ids[i], completion_ids[i],
                                                      completion_only_loss=completion_only_loss,
                                                      conversational=conversational_pc, eos_token_id=eos)
        elif fmt == "text":
            ids = _with_eos(text_ids[i], eos)
            mask, first = [1] * len(ids), 1
        else:
            ids, mask, first = encode_messages(tokenizer, row["messages"], assistant_only_loss=completion_only_loss)
            # the conversation ends at its last end of turn, where the sampler stops (not the template's newline)
            ids = end_at_last_stop(ids, tokenizer)
            mask = mask[: len(ids)]
        if len(ids) > max_length:
            if truncation == "error":
                raise DataError(f"{where}: {len(ids)} tokens is longer than max_length {max_length} "
                                "(set truncation: truncate or drop, or raise max_length)")
            if truncation == "drop" or first >= max_length:
                # No room for a single target token: keeping it would train on an empty completion.
                stats.dropped_too_long += 1
                continue
            ids, mask = ids[:max_length], mask[:max_length]
            stats.truncated += 1
        if sum(mask[1:]) == 0:  # nothing to learn from (a target can only be a predicted position)
            stats.dropped_too_long += 1
            continue
        examples.append({"input_ids": ids, "response_mask": mask})
        stats.tokens += len(ids)
        stats.loss_tokens += sum(mask[1:])
    stats.examples = len(examples)
    warn_unknown_tokens(tokenizer, [ex["input_ids"] for ex in examples], str(source))
    if stats.dropped_too_long or stats.truncated:
        print(f"note: {source}: {stats.truncated} examples truncated and {stats.dropped_too_long} dropped "
              f"at max_length {max_length} (truncation: {truncation})", file=sys.stderr, flush=True)
    if not examples:
        raise DataError(f"{source}: no examples left after truncation at max_length {max_length}")
    return examples, stats


# ----------------------------------------------------------------------------- collators
def pad_sequences(seqs: Sequence[Sequence[int]], pad_value: int, side: Literal["left", "right"],
                  pad_to_multiple_of: int | None = None) -> torch.Tensor:
    """Stack integer lists into a ``[B, T]`` LongTensor padded with ``pad_value`` on ``side``."""
    if side not in ("left", "right"):
        raise ValueError(f"padding side must be 'left' or 'right', got {side!r}")
    width = max((len(s) for s in seqs), default=0)
    if pad_to_multiple_of:
        width = math.ceil(width / pad_to_multiple_of) * pad_to_multiple_of
    # padded as Python lists and converted in one call: a tensor per row and a copy into the batch cost 4x as
    # much (1.2 against 0.3 ms for an SFT batch of 32 rows' three fields, 2-3% of the demo's SFT step)
    if side == "right":
        rows = [[*s, *[pad_value] * (width - len(s))] for s in seqs]
    else:
        rows = [[*[pad_value] * (width - len(s)), *s] for s in seqs]
    return torch.tensor(rows, dtype=torch.long).reshape(len(seqs), width)


@dataclass
class LMCollator:
    """Pads ``{"input_ids", "response_mask"}`` examples into ``input_ids``, ``attention_mask`` and
    ``response_mask`` ``[B, T]`` tensors; the padding side is explicit (right for training)."""

    pad_token_id: int
    padding_side: Literal["left", "right"] = "right"
    pad_to_multiple_of: int | None = None

    def __call__(self, features: Iterable[Mapping[str, Sequence[int]]]) -> dict[str, torch.Tensor]:
        features = list(features)
        ids = [f["input_ids"] for f in features]
        args = (self.padding_side, self.pad_to_multiple_of)
        return {"input_ids": pad_sequences(ids, self.pad_token_id, *args),
                "attention_mask": pad_sequences([[1] * len(x) for x in ids], 0, *args),
                "response_mask": pad_sequences([f["response_mask"] for f in features], 0, *args)}
