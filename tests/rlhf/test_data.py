"""rlhf.data: every source kind, exact loss masks, every bad-row case, truncation, collators."""

from __future__ import annotations

import json

import pytest
import torch

from rlhf.data import (DataError, LMCollator, build_lm_dataset, encode_messages, load_rows, pad_sequences,
                       read_records, validate_field)

ROWS = [{"prompt": "the movie was", "completion": "great ."},
        {"prompt": "i thought the acting", "completion": "was bad ."},
        {"prompt": "this movie was", "completion": "good and entertaining ."}]
PC = {"prompt": "text", "completion": "text"}


def _jsonl(path, rows):
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return path


# ----------------------------------------------------------------------------- sources
@pytest.mark.parametrize("kind", ["jsonl", "json", "csv", "parquet", "disk", "disk_dict"])
def test_every_source_kind_gives_the_same_rows(tmp_path, kind):
    import datasets

    ds = datasets.Dataset.from_list(ROWS)
    if kind == "jsonl":
        src = _jsonl(tmp_path / "d.jsonl", ROWS)
    elif kind == "json":
        src = tmp_path / "d.json"
        src.write_text(json.dumps(ROWS, indent=1))
    elif kind == "csv":
        src = tmp_path / "d.csv"
        ds.to_csv(str(src), index=False)
    elif kind == "parquet":
        src = tmp_path / "d.parquet"
        ds.to_parquet(str(src))
    elif kind == "disk":
        src = tmp_path / "disk"
        ds.save_to_disk(str(src))
    else:
        src = tmp_path / "disk_dict"
        datasets.DatasetDict({"train": datasets.Dataset.from_list(ROWS[:1]), "test": ds}).save_to_disk(str(src))
    rows = load_rows(src, fields=PC, split="test")
    assert rows.rows == ROWS and rows.n_invalid == 0 and len(rows.where) == 3


def test_missing_split_and_missing_file(tmp_path):
    import datasets

    datasets.DatasetDict({"train": datasets.Dataset.from_list(ROWS)}).save_to_disk(str(tmp_path / "dd"))
    with pytest.raises(DataError, match="no split 'test'.*splits: train"):
        read_records(tmp_path / "dd", split="test")
    with pytest.raises(DataError, match="no such data file"):
        read_records(str(tmp_path / "nope.jsonl"))


def test_hub_name_offline_is_a_user_error():
    with pytest.raises(DataError, match="not loadable as a hub data set"):
        read_records("no-such-owner/no-such-dataset-xyz", split="train")


# ----------------------------------------------------------------------------- bad rows
BAD = [
    ('{"prompt": "the movie was"}', "field 'completion' is missing"),
    ('{"prompt": "the movie was", "completion": ""}', "field 'completion' is empty"),
    ('{"prompt": "the movie was", "completion": "   "}', "field 'completion' is empty"),
    ('{"prompt": "the movie was", "completion": 5}', "field 'completion' must be a string, got integer"),
    ('{"prompt": ["the"], "completion": "great ."}', "field 'prompt' message 1 must be an object"),
    ('{"prompt": null, "completion": "great ."}', "field 'prompt' is missing"),
    ('{"prompt": "the movie was", "completion": "great ."', "malformed JSON"),
    ('["the movie was", "great ."]', "expected a JSON object"),
]


@pytest.mark.parametrize("line,message", BAD)
def test_bad_row_names_file_line_and_field(tmp_path, line, message):
    good = json.dumps(ROWS[0])
    path = tmp_path / "bad.jsonl"
    path.write_text(f"{good}\n\n{good}\n{line}\n{good}\n")  # the bad row is on line 4 (blank line 2 skipped)
    with pytest.raises(DataError) as e:
        load_rows(path, fields={"prompt": "text_or_messages", "completion": "text_or_messages"})
    assert f"{path} line 4" in str(e.value) and message in str(e.value), str(e.value)
    rows = load_rows(path, fields={"prompt": "text_or_messages", "completion": "text_or_messages"}, skip_invalid=True)
    assert len(rows) == 3 and rows.n_invalid == 1 and rows.n_read == 4
    assert [w.rsplit(" ", 1)[1] for w in rows.where] == ["1", "3", "5"]


def test_bad_rows_in_csv_and_json_name_the_row(tmp_path):
    csv = tmp_path / "d.csv"
    csv.write_text("prompt,completion\nthe movie was,great .\nthis movie was,\n")
    with pytest.raises(DataError, match=r"d.csv row 2: field 'completion' is missing"):
        load_rows(csv, fields=PC)
    js = tmp_path / "d.json"
    js.write_text(json.dumps([ROWS[0], {"prompt": "x", "completion": 3.5}]))
    with pytest.raises(DataError, match=r"d.json row 2: field 'completion' must be a string, got number"):
        load_rows(js, fields=PC)
    broken = tmp_path / "broken.json"
    broken.write_text('[\n{"prompt": "a",\n "completion" "b"}\n]')
    with pytest.raises(DataError, match=r"broken.json line 3: malformed JSON"):
        load_rows(broken, fields=PC)


def test_all_rows_invalid_is_an_error_even_when_skipping(tmp_path):
    path = _jsonl(tmp_path / "d.jsonl", [{"prompt": "a"}, {"prompt": "b"}])
    with pytest.raises(DataError, match="no valid rows"):
        load_rows(path, fields=PC, skip_invalid=True)


def test_validate_field_kinds():
    assert validate_field("x", "text") is None
    assert validate_field([{"role": "user", "content": "hi"}], "messages") is None
    assert "role" in validate_field([{"role": "robot", "content": "hi"}], "messages")
    assert validate_field(1, "int") is None and validate_field(True, "int") is not None
    assert validate_field(float("nan"), "float") is not None


def test_preference_style_fields_reuse_the_validation(tmp_path):
    path = _jsonl(tmp_path / "p.jsonl", [{"chosen": "good .", "rejected": "bad ."},
                                         {"prompt": "the movie was", "chosen": "good .", "rejected": 3}])
    with pytest.raises(DataError, match=r"p.jsonl line 2: field 'rejected' must be a string"):
        load_rows(path, fields={"chosen": "text", "rejected": "text"}, optional={"prompt": "text"})
    rows = load_rows(path, fields={"chosen": "text", "rejected": "text"}, optional={"prompt": "text"},
                     skip_invalid=True)
    assert rows.rows == [{"chosen": "good .", "rejected": "bad ."}]


# ----------------------------------------------------------------------------- masks
def test_prompt_completion_mask_is_exactly_the_completion(tmp_path, tokenizer):
    path = _jsonl(tmp_path / "d.jsonl", ROWS[:1])
    (ex,), stats = build_lm_dataset(path, tokenizer)
    assert tokenizer.convert_ids_to_tokens(ex["input_ids"]) == ["the", "movie", "was", "great", ".", "<eos>"]
    assert ex["response_mask"] == [0, 0, 0, 1, 1, 1]
    assert stats.format == "prompt_completion" and stats.loss_tokens == 3
    (ex,), _ = build_lm_dataset(path, tokenizer, completion_only_loss=False)
    assert ex["response_mask"] == [1] * 6


def test_text_mask_is_every_token(tmp_path, tokenizer):
    path = _jsonl(tmp_path / "d.jsonl", [{"text": "the movie was great ."}])
    (ex,), stats = build_lm_dataset(path, tokenizer)
    assert tokenizer.convert_ids_to_tokens(ex["input_ids"])[-1] == "<eos>" and ex["response_mask"] == [1] * 6
    assert stats.format == "text"


def test_chat_mask_is_exactly_the_assistant_turns(tmp_path, tokenizer):
    messages = [{"role": "system", "content": "be nice"}, {"role": "user", "content": "the movie was"},
                {"role": "assistant", "content": "great ."}, {"role": "user", "content": "and the acting"},
                {"role": "assistant", "content": "was bad ."}]
    ids, mask, first = encode_messages(tokenizer, messages)
    tokens = tokenizer.convert_ids_to_tokens(ids)
    # <bos> system : be nice <eos> user : the movie was <eos> assistant : great . <eos> user : and the acting
    # <eos> assistant : was bad . <eos>
    assert tokens[:3] == ["<bos>", "system", ":"] and len(tokens) == 29
    expected = [0] * len(tokens)
    for i in (14, 15, 16, 25, 26, 27, 28):  # "great . <eos>", "was bad . <eos>"
        expected[i] = 1
    assert mask == expected and first == 14
    assert [tokens[i] for i, m in enumerate(mask) if m] == ["great", ".", "<eos>", "was", "bad", ".", "<eos>"]
    path = _jsonl(tmp_path / "chat.jsonl", [{"messages": messages}])
    (ex,), stats = build_lm_dataset(path, tokenizer, max_length=64)
    assert stats.format == "messages" and ex["response_mask"] == expected


def test_chat_without_assistant_turn_is_a_bad_row(tmp_path, tokenizer):
    path = _jsonl(tmp_path / "chat.jsonl", [{"messages": [{"role": "user", "content": "hi"}]}])
    with pytest.raises(DataError, match="line 1: field 'messages' has no assistant message"):
        build_lm_dataset(path, tokenizer)


def test_conversational_prompt_completion_uses_the_chat_template(tmp_path, tokenizer):
    row = {"prompt": [{"role": "user", "content": "the movie was"}],
           "completion": [{"role": "assistant", "content": "great ."}]}
    (ex,), stats = build_lm_dataset(_jsonl(tmp_path / "c.jsonl", [row]), tokenizer)
    tokens = tokenizer.convert_ids_to_tokens(ex["input_ids"])
    assert tokens == ["<bos>", "user", ":", "the", "movie", "was", "<eos>", "assistant", ":", "great", ".", "<eos>"]
    assert ex["response_mask"] == [0] * 9 + [1, 1, 1]


# ----------------------------------------------------------------------------- truncation
def test_truncation_modes(tmp_path, tokenizer):
    rows = [{"prompt": "the movie was", "completion": "good and entertaining and great ."},  # 10 tokens
            {"prompt": "the movie was", "completion": "great ."}]  # 6 tokens
    path = _jsonl(tmp_path / "d.jsonl", rows)
    with pytest.raises(DataError, match=r"d.jsonl line 1: 10 tokens is longer than max_length 6"):
        build_lm_dataset(path, tokenizer, max_length=6, truncation="error")
    kept, stats = build_lm_dataset(path, tokenizer, max_length=6, truncation="drop")
    assert len(kept) == 1 and stats.dropped_too_long == 1 and stats.truncated == 0
    kept, stats = build_lm_dataset(path, tokenizer, max_length=6, truncation="truncate")
    assert len(kept) == 2 and stats.truncated == 1 and kept[0]["response_mask"] == [0, 0, 0, 1, 1, 1]


def test_a_prompt_that_leaves_no_room_is_never_kept_with_an_empty_completion(tmp_path, tokenizer):
    rows = [{"prompt": "i thought the acting was very", "completion": "great ."},  # 6 prompt tokens
            {"prompt": "the movie was", "completion": "great ."}]
    path = _jsonl(tmp_path / "d.jsonl", rows)
    with pytest.raises(DataError, match="line 1"):
        build_lm_dataset(path, tokenizer, max_length=6, truncation="error")
    for mode in ("drop", "truncate"):
        kept, stats = build_lm_dataset(path, tokenizer, max_length=6, truncation=mode)
        assert len(kept) == 1 and stats.dropped_too_long == 1
        assert all(sum(ex["response_mask"][1:]) > 0 for ex in kept)


# ----------------------------------------------------------------------------- collators
def test_collator_pads_on_the_explicit_side():
    feats = [{"input_ids": [5, 6, 7], "response_mask": [0, 1, 1]}, {"input_ids": [8], "response_mask": [1]}]
    right = LMCollator(pad_token_id=0, padding_side="right")(feats)
    assert right["input_ids"].tolist() == [[5, 6, 7], [8, 0, 0]]
    assert right["attention_mask"].tolist() == [[1, 1, 1], [1, 0, 0]]
    assert right["response_mask"].tolist() == [[0, 1, 1], [1, 0, 0]]
    left = LMCollator(pad_token_id=0, padding_side="left")(feats)
    assert left["input_ids"].tolist() == [[5, 6, 7], [0, 0, 8]]
    assert left["attention_mask"].tolist() == [[1, 1, 1], [0, 0, 1]]
    assert pad_sequences([[1, 2, 3]], 0, "right", pad_to_multiple_of=4).tolist() == [[1, 2, 3, 0]]
    with pytest.raises(ValueError):
        pad_sequences([[1]], 0, "middle")  # type: ignore[arg-type]
    assert right["input_ids"].dtype == torch.long


def test_pad_sequences_equals_a_naive_loop():
    """Rows of any length (empty ones, tuples, ranges), both sides, a multiple of 8 or none, no rows at all."""
    import random

    rng = random.Random(3)
    seqs = [[rng.randrange(1, 50) for _ in range(rng.randrange(0, 12))] for _ in range(9)]
    seqs += [(), (7, 8), range(3, 6)]
    for side in ("left", "right"):
        for multiple in (None, 8):
            width = max(len(s) for s in seqs)
            width = -(-width // multiple) * multiple if multiple else width
            want = torch.full((len(seqs), width), -1, dtype=torch.long)
            for i, s in enumerate(seqs):
                for j, v in enumerate(s):
                    want[i, j if side == "right" else width - len(s) + j] = v
            got = pad_sequences(seqs, -1, side, pad_to_multiple_of=multiple)
            assert got.dtype == torch.long and torch.equal(got, want)
    assert pad_sequences([], 0, "right").shape == (0, 0)
    assert pad_sequences([[], []], 0, "left").shape == (2, 0)


# ----------------------------------------------------------------------------- batched encoding
def test_batched_encodings_equal_one_text_at_a_time(tmp_path, tokenizer):
    """build_lm_dataset and build_preference_dataset encode all texts in one tokenizer call each (encode_texts);
    the examples must be exactly those of encoding row by row (encode_text, encode_prompt_completion,
    encode_prompt_response), on the task's word tokenizer and on a byte-level BPE that adds a BOS."""
    from rlhf.data import encode_prompt_completion, encode_text, encode_texts
    from rlhf.pairs import build_preference_dataset, encode_prompt_response
    from tests.rlhf import tiny_models

    bpe = tiny_models.save_tokenizer(tiny_models.build_bpe(tiny_models.corpus(200)),
                                     tiny_models.TOKENIZERS["bos_markers"], tmp_path / "bpe")
    texts = tiny_models.corpus(40, seed=3)
    rows = [{"prompt": " ".join(t.split()[:3]), "completion": " " + " ".join(t.split()[3:])} for t in texts]
    rows += [{"prompt": "x", "completion": "y"}, {"prompt": "  spaced  ", "completion": "é ü ."}]
    pc = _jsonl(tmp_path / "pc.jsonl", rows)
    tx = _jsonl(tmp_path / "tx.jsonl", [{"text": t} for t in texts])
    pairs = _jsonl(tmp_path / "pairs.jsonl", [{"prompt": r["prompt"], "chosen": r["completion"], "rejected": "bad ."}
                                              for r in rows])
    for tok in (tokenizer, bpe):
        assert encode_texts(tok, texts) == [encode_text(tok, t) for t in texts] and encode_texts(tok, []) == []
        examples, _ = build_lm_dataset(pc, tok, max_length=4096)
        one_by_one = [encode_prompt_completion(tok, r["prompt"], r["completion"]) for r in rows]
        assert [(e["input_ids"], e["response_mask"]) for e in examples] == [(i, m) for i, m, _ in one_by_one]
        examples, _ = build_lm_dataset(tx, tok, max_length=4096)
        eos = tok.eos_token_id
        assert [e["input_ids"] for e in examples] == [encode_text(tok, t) + [eos] for t in texts]
        examples, _ = build_preference_dataset(pairs, tok, max_length=4096)
        for e, r in zip(examples, rows, strict=True):
            p, c = encode_prompt_response(tok, r["prompt"], r["completion"])
            assert (e["prompt_ids"], e["chosen_ids"]) == (p, c)
            assert e["rejected_ids"] == encode_prompt_response(tok, r["prompt"], "bad .")[1]


def test_encode_texts_equals_transformers_own_call(tmp_path, tokenizer):
    """encode_texts calls a fast tokenizer's Rust encoder directly (_rust_encoder): its ids must be exactly those
    of transformers' own call, for every tokenizer variant of the architecture tests and the task's word
    tokenizer, with texts that hold special tokens, after a call that left padding and truncation set on the
    Rust tokenizer, and with split_special_tokens; a tokenizer class with its own __call__ takes that call."""
    from rlhf.data import _rust_encoder, encode_texts
    from tests.rlhf import tiny_models

    bpe = tiny_models.build_bpe(tiny_models.corpus(200))
    toks = [tokenizer] + [tiny_models.save_tokenizer(bpe, spec, tmp_path / name)
                          for name, spec in tiny_models.TOKENIZERS.items()]
    texts = tiny_models.corpus(30, seed=5) + ["", " ", "é ü .", "a<|im_end|>b", "<|im_start|>user\nhi"]
    for tok in toks:
        assert _rust_encoder(tok) is not None
        want = tok(texts, add_special_tokens=False)["input_ids"]
        assert encode_texts(tok, texts) == want
        tok.backend_tokenizer.enable_truncation(3)  # as a padded, truncated call of transformers leaves them
        tok.backend_tokenizer.enable_padding(length=8, pad_id=0)
        assert encode_texts(tok, texts) == want
        tok.split_special_tokens = True
        try:
            assert encode_texts(tok, texts) == tok(texts, add_special_tokens=False)["input_ids"]
        finally:
            tok.split_special_tokens = False
        assert encode_texts(tok, texts) == want

    class OwnCall(type(tokenizer)):
        def __call__(self, *args, **kwargs):  # e.g. a model's tokenizer that rewrites its texts first
            return super().__call__(*args, **kwargs)

    own = OwnCall.__new__(OwnCall)
    own.__dict__.update(tokenizer.__dict__)
    assert _rust_encoder(own) is None
    assert encode_texts(own, texts) == tokenizer(texts, add_special_tokens=False)["input_ids"]


def test_encode_texts_encodes_each_distinct_text_once_and_returns_a_list_per_text(tokenizer):
    """Repeated texts (a prompt per completion, a response in several pairs) are encoded once; each text still
    gets its own list, equal to its own encoding, so a caller that changes one changes no other."""
    from rlhf.data import encode_text, encode_texts

    texts = ["the movie was great .", "it was bad .", "the movie was great .", "", "it was bad .", "the movie was great ."]
    got = encode_texts(tokenizer, texts)
    assert got == [encode_text(tokenizer, t) for t in texts]
    assert len({id(ids) for ids in got}) == len(texts)
    got[0].append(-1)
    assert got[2] == got[5] == encode_text(tokenizer, texts[0])

    class Counting(type(tokenizer)):  # transformers' call (its own __call__), which sees the texts asked for
        def __call__(self, batch, *args, **kwargs):
            seen.append(list(batch))
            return super().__call__(batch, *args, **kwargs)

    seen: list[list[str]] = []
    own = Counting.__new__(Counting)
    own.__dict__.update(tokenizer.__dict__)
    assert encode_texts(own, texts) == [encode_text(tokenizer, t) for t in texts]
    assert seen == [["the movie was great .", "it was bad .", ""]]


def test_gc_paused_restores_the_collector_state():
    """Data loading pauses the cyclic collector (gc_paused) and puts it back as it was, also after an error."""
    import gc

    from rlhf.data import gc_paused

    seen = []

    @gc_paused
    def load(fail=False):
        seen.append(gc.isenabled())
        if fail:
            raise ValueError("bad row")
        return 7

    assert gc.isenabled()
    assert load() == 7 and seen == [False] and gc.isenabled()
    with pytest.raises(ValueError):
        load(fail=True)
    assert gc.isenabled()
    gc.disable()
    try:
        load()
        assert not gc.isenabled()  # a caller's own pause is left alone
    finally:
        gc.enable()
