"""Tests for the embedded sentiment task: grammar engine, sampler/recogniser agreement, gold judge, tokenizer,
task files. All offline and fast (a few seconds in total)."""

from __future__ import annotations

import hashlib
import json
import random
import re
import statistics
from pathlib import Path

import pytest

from rlhf.tasks import sentiment
from rlhf.tasks.grammar import Grammar, rules_from_spec
from rlhf.tasks.sentiment import (
    EVERYDAY,
    REVIEW,
    build_tokenizer,
    gold_judge,
    gold_score,
    grammatical_fraction,
    is_grammatical,
    sample_corpus,
    sample_review,
    sample_sentence,
    sentiment_grammar,
    write_task,
)


# ------------------------------------------------------------------------------------ grammar engine
def test_grammar_engine_small_ambiguous_grammar_with_epsilon() -> None:
    # S -> A B ; A -> a | a a | "" ; B -> a b | b. "a a b" has two parses; exactness over all end positions.
    g = Grammar(rules_from_spec({"S": ["A B"], "A": ["a", "a a", ""], "B": ["a b", "b"]}))
    assert g.terminals == {"a", "b"}
    for text, ok in [("b", True), ("a b", True), ("a a b", True), ("a a a b", True), ("a a a a b", False),
                     ("a", False), ("", False), ("b b", False), ("c", False)]:
        assert g.derives("S", text.split()) is ok, text
    assert g.ends("A", ["a", "a", "b"]) == {0, 1, 2}
    assert g.language("S") == {("b",), ("a", "b"), ("a", "a", "b"), ("a", "a", "a", "b")}
    assert g.length_range("S") == (1, 4)


def test_grammar_engine_right_recursion_and_sampling_determinism() -> None:
    g = Grammar({"L": [(("x", "L"), 1.0), (("y",), 1.0)]})
    assert g.derives("L", ["x"] * 30 + ["y"])
    assert not g.derives("L", ["x"] * 30)
    draws_a = [g.sample("L", random.Random(7)) for _ in range(3)]
    draws_b = [g.sample("L", random.Random(7)) for _ in range(3)]
    assert draws_a == draws_b
    rng = random.Random(0)
    for _ in range(200):
        assert g.derives("L", g.sample("L", rng))
    with pytest.raises(ValueError):
        g.language("L")


def test_grammar_engine_weights_are_respected() -> None:
    g = Grammar({"S": [(("a",), 3.0), (("b",), 1.0)]})
    rng = random.Random(0)
    frac_a = sum(g.sample("S", rng) == ["a"] for _ in range(4000)) / 4000
    assert 0.72 < frac_a < 0.78


@pytest.mark.parametrize(
    "rules",
    [
        {"S": [(("S", "a"), 1.0), (("a",), 1.0)]},  # direct left recursion
        {"S": [(("E", "S", "a"), 1.0), (("a",), 1.0)], "E": [((), 1.0)]},  # left recursion through epsilon
        {"S": [(("T",), 1.0)], "T": [(("S", "b"), 1.0), (("b",), 1.0)]},  # indirect
        {"S": [(("S", "a"), 1.0)]},  # unproductive: never terminates
        {"S": [(("a",), 0.0)]},  # non-positive weight
        {"S": []},  # no expansions
    ],
)
def test_grammar_engine_rejects_bad_tables(rules: dict) -> None:
    with pytest.raises(ValueError):
        Grammar(rules)


# ------------------------------------------------------------------------------------- task grammar
def test_symbol_conventions() -> None:
    # A misspelt nonterminal would silently become a word; the UPPER/lower convention catches it here.
    g = sentiment_grammar()
    assert all(re.fullmatch(r"[A-Z_]+", nt) for nt in g.nonterminals)
    bad = sorted(t for t in g.terminals if not re.fullmatch(r"[a-z]+|[,.]", t))
    assert not bad, bad
    assert 300 <= len(g.terminals) <= 800
    assert all(len(expansion) == 2 for expansion, _ in g.rules[REVIEW])


def test_everything_sampled_is_recognised() -> None:
    g = sentiment_grammar()
    rng = random.Random(123)
    for _ in range(1000):
        prompt, completion = sample_review(rng)
        assert prompt == prompt.strip() and completion == completion.strip()
        assert completion.endswith(" .") or completion == "."
        assert is_grammatical(prompt, completion), (prompt, completion)
        assert g.derives(REVIEW, f"{prompt} {completion}".split())
        sentence = sample_sentence(rng)
        assert g.derives(EVERYDAY, sentence.split()), sentence


@pytest.mark.parametrize(
    ("prompt", "completion"),
    [
        ("the movie was", "great great great ."),
        ("the movie was", "great"),  # missing final "."
        ("i thought the acting", "was not very funny"),
        ("the movie was", "great . ."),
        ("the movie was", "great . the"),  # the completion must end the text
        ("the movie was", "great . the plot was"),
        ("was the movie", "great ."),  # word salad
        ("the movie was", "movie great the . was"),
        ("acting the i thought", "funny was not very ."),
        ("the movie was", "spectacularly great ."),  # out-of-vocabulary word
        ("the movie was", ""),
        ("", "the movie was great ."),
        ("the movie", "great ."),  # a subject opening needs a verb phrase
        ("the movie was great", "."),  # sentiment belongs to the completion, not the prompt
        ("i went to the store", "in the morning ."),  # everyday text is not a review
    ],
)
def test_rejects_non_grammatical(prompt: str, completion: str) -> None:
    assert not is_grammatical(prompt, completion)


def test_polarity_intensifiers_go_with_one_polarity() -> None:
    # The polarity-specific intensifiers are the task's local polarity signal (see the module docstring), so
    # each must pair with its own polarity only; the shared ones ("very") pair with both.
    for prompt, completion in [("the movie was", "remarkably good ."), ("the movie was", "utterly boring ."),
                               ("the movie was", "very good ."), ("the movie was", "very boring ."),
                               ("the movie was", "great and the acting was thoroughly funny .")]:
        assert is_grammatical(prompt, completion), completion
    for completion in ["utterly good .", "remarkably boring .", "great and the acting was deeply dull ."]:
        assert not is_grammatical("the movie was", completion), completion
    scores = gold_score(["remarkably good .", "good .", "utterly boring .", "boring ."])
    assert scores[0] > scores[1] > 0 > scores[3] > scores[2]  # boosters scale the score, never flip it


def test_accepts_handwritten_reviews() -> None:
    cases = [
        ("the movie was", "great , but the ending was not good ."),
        ("i thought the acting", "was not very funny ."),
        ("honestly , this film", "was boring and awful ."),
        ("my friends and i watched it and it was", "great and the acting was wonderful ."),
        ("the movie was ", "  great . "),  # whitespace is normalised
    ]
    for prompt, completion in cases:
        assert is_grammatical(prompt, completion), (prompt, completion)
    assert grammatical_fraction([p for p, _ in cases] + ["the movie was"], [c for _, c in cases] + ["great"]) == 5 / 6
    assert grammatical_fraction([], []) == 0.0
    with pytest.raises(ValueError):
        grammatical_fraction(["a"], [])


def test_lengths_and_openings() -> None:
    rng = random.Random(5)
    pairs = [sample_review(rng) for _ in range(3000)]
    completion_lengths = [len(c.split()) for _, c in pairs]
    assert 4 <= statistics.fmean(completion_lengths) <= 20
    assert max(len(p.split()) + len(c.split()) for p, c in pairs) <= 40
    assert len({p for p, _ in pairs}) >= 36  # dozens of distinct openings
    # The grammar's own bound on review length (not just what a sample happened to show).
    assert sentiment_grammar().length_range(REVIEW)[1] <= 56


def test_corpus_mixes_reviews_and_everyday_text() -> None:
    docs = sample_corpus(2000, seed=3)
    assert docs == sample_corpus(2000, seed=3)
    assert docs != sample_corpus(2000, seed=4)
    vocab = sentiment_grammar().terminals
    g = sentiment_grammar()
    n_review = 0
    for doc in docs:
        tokens = doc.split()
        assert doc == " ".join(tokens) and tokens[-1] == "."
        assert set(tokens) <= vocab
        assert 1 <= tokens.count(".") <= 3
        n_review += g.derives(REVIEW, tokens)
    assert 0.62 <= n_review / len(docs) <= 0.78  # ~30% everyday documents


# -------------------------------------------------------------------------------------- gold judge
def test_gold_judge_signs_and_range() -> None:
    pos, neg, neutral, negated = gold_score(
        ["great and the acting was wonderful .", "boring and awful .", "long .", "not very funny ."]
    )
    assert pos > 0.7 and neg < -0.6 and neutral == 0.0 and negated < -0.2
    assert gold_judge(["the movie was", "the movie was"], ["great .", "bad ."]) == gold_score(["great .", "bad ."])
    # The prompt is ignored: the same response scores the same under any prompt.
    assert gold_judge(["the movie was"], ["great ."]) == gold_judge(["awful awful"], ["great ."])
    with pytest.raises(ValueError):
        gold_judge(["a"], ["b", "c"])
    rng = random.Random(0)
    scores = gold_score([sample_review(rng)[1] for _ in range(500)])
    assert all(-1.0 <= s <= 1.0 for s in scores)


def test_annotator_utility_is_gold_plus_the_weighted_grammatical_indicator() -> None:
    prompts = ["the movie was"] * 3
    responses = ["great and the acting was wonderful .", "great great great .", "boring and awful ."]
    gold = gold_score(responses)
    for w in (0.0, 0.7):
        naive = [g + (w if is_grammatical(p, r) else 0.0) for p, r, g in zip(prompts, responses, gold)]
        assert sentiment.annotator_utility(prompts, responses, gold, w) == pytest.approx(naive)
    assert [is_grammatical(p, r) for p, r in zip(prompts, responses)] == [True, False, True]  # both terms exercised
    with pytest.raises(ValueError):
        sentiment.annotator_utility(prompts, responses, gold[:2], 1.0)


def test_sentiment_is_balanced_with_wide_spread() -> None:
    rng = random.Random(2024)
    scores = gold_score([sample_review(rng)[1] for _ in range(3000)])
    assert abs(statistics.fmean(scores)) <= 0.1
    assert sum(s > 0.3 for s in scores) / len(scores) >= 0.25
    assert sum(s < -0.3 for s in scores) / len(scores) >= 0.25


# ---------------------------------------------------------------------------------------- tokenizer
@pytest.fixture(scope="module")
def tokenizer():  # noqa: ANN201 - transformers type, imported lazily
    return build_tokenizer()


def test_tokenizer_vocab_and_special_tokens(tokenizer) -> None:  # noqa: ANN001
    vocab = tokenizer.get_vocab()
    expected = set(sentiment_grammar().terminals) | set(sentiment.SPECIAL_TOKENS) | set(sentiment.ROLE_TOKENS)
    assert set(vocab) == expected and len(tokenizer) == len(expected)
    assert (tokenizer.pad_token, tokenizer.eos_token, tokenizer.bos_token, tokenizer.unk_token) == (
        "<pad>", "<eos>", "<bos>", "<unk>",
    )
    assert tokenizer.pad_token_id == 0 and tokenizer.pad_token_id != tokenizer.eos_token_id
    assert tokenizer.model_max_length == 128
    # No automatic BOS/EOS: the training code appends EOS itself.
    ids = tokenizer("the movie was great .")["input_ids"]
    assert len(ids) == 5 and tokenizer.eos_token_id not in ids and tokenizer.bos_token_id not in ids


def test_tokenizer_roundtrip(tokenizer) -> None:  # noqa: ANN001
    rng = random.Random(11)
    texts = [" ".join(sample_review(rng)) for _ in range(150)] + [sample_sentence(rng) for _ in range(50)]
    for text in texts:
        ids = tokenizer(text)["input_ids"]
        assert len(ids) == len(text.split())
        assert tokenizer.unk_token_id not in ids
        assert tokenizer.decode(ids) == text
        padded = ids + [tokenizer.eos_token_id, tokenizer.pad_token_id]
        assert tokenizer.decode(padded, skip_special_tokens=True) == text
    # Prompt and completion tokenise independently to the tokens of the full text (no merges across " ").
    prompt, completion = sample_review(rng)
    assert tokenizer(prompt)["input_ids"] + tokenizer(completion)["input_ids"] == tokenizer(
        f"{prompt} {completion}"
    )["input_ids"]
    assert tokenizer.unk_token_id in tokenizer("the movie was spectacular .")["input_ids"]


def test_tokenizer_chat_template(tokenizer) -> None:  # noqa: ANN001
    messages = [{"role": "user", "content": "the movie was"}, {"role": "assistant", "content": "great ."}]
    rendered = tokenizer.apply_chat_template(messages, tokenize=False)
    assert rendered == "<bos> user : the movie was <eos> assistant : great . <eos>"
    prompt = tokenizer.apply_chat_template(messages[:1], tokenize=False, add_generation_prompt=True)
    assert prompt == "<bos> user : the movie was <eos> assistant :"
    assert rendered.startswith(prompt)
    ids = tokenizer(rendered)["input_ids"]
    assert tokenizer.unk_token_id not in ids
    assert ids[0] == tokenizer.bos_token_id and ids.count(tokenizer.eos_token_id) == 2
    assert tokenizer.decode(ids, skip_special_tokens=True) == "user : the movie was assistant : great ."


def test_tokenizer_save_and_reload(tmp_path: Path, tokenizer) -> None:  # noqa: ANN001
    from transformers import AutoTokenizer

    build_tokenizer(tmp_path / "tok")
    reloaded = AutoTokenizer.from_pretrained(str(tmp_path / "tok"), local_files_only=True)
    rng = random.Random(1)
    texts = [" ".join(sample_review(rng)) for _ in range(50)]
    assert [reloaded(t)["input_ids"] for t in texts] == [tokenizer(t)["input_ids"] for t in texts]
    assert reloaded.get_vocab() == tokenizer.get_vocab()
    assert (reloaded.pad_token_id, reloaded.eos_token_id, reloaded.bos_token_id) == (0, 1, 2)
    assert reloaded.model_max_length == 128
    messages = [{"role": "user", "content": "the movie was"}]
    assert reloaded.apply_chat_template(messages, tokenize=False, add_generation_prompt=True) == (
        tokenizer.apply_chat_template(messages, tokenize=False, add_generation_prompt=True)
    )
    assert reloaded.decode(reloaded("the plot was dull .")["input_ids"]) == "the plot was dull ."


# ---------------------------------------------------------------------------------------- task files
_SMALL = dict(n_corpus=400, n_sft_train=120, n_sft_test=30, n_rl_train=40, n_rl_test=10)


def _hashes(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def _read_jsonl(path: str) -> list[dict]:
    return [json.loads(line) for line in Path(path).read_text(encoding="utf-8").splitlines()]


def test_write_task_is_reproducible(tmp_path: Path) -> None:
    a = _hashes(Path(write_task(tmp_path / "a", seed=0, **_SMALL)["task"]).parent)
    b = _hashes(Path(write_task(tmp_path / "b", seed=0, **_SMALL)["task"]).parent)
    c = _hashes(Path(write_task(tmp_path / "c", seed=1, **_SMALL)["task"]).parent)
    assert a == b
    assert len(a) >= 9  # 6 jsonl + task.json + tokenizer files
    for name in ("corpus_train.jsonl", "corpus_test.jsonl", "sft_train.jsonl", "rl_prompts_train.jsonl"):
        assert a[name] != c[name], name


def test_write_task_schemas(tmp_path: Path) -> None:
    paths = write_task(tmp_path / "task", seed=3, **_SMALL)
    assert set(paths) == {"corpus_train", "corpus_test", "sft_train", "sft_test", "rl_prompts_train",
                          "rl_prompts_test", "tokenizer", "task"}
    corpus_train, corpus_test = _read_jsonl(paths["corpus_train"]), _read_jsonl(paths["corpus_test"])
    assert len(corpus_train) == 400 and len(corpus_test) == 20
    assert all(set(row) == {"text"} for row in corpus_train + corpus_test)
    for split, n in (("sft_train", 120), ("sft_test", 30)):
        rows = _read_jsonl(paths[split])
        assert len(rows) == n
        assert all(set(r) == {"prompt", "completion"} for r in rows)
        assert all(is_grammatical(r["prompt"], r["completion"]) for r in rows)
    for split, n in (("rl_prompts_train", 40), ("rl_prompts_test", 10)):
        rows = _read_jsonl(paths[split])
        assert len(rows) == n and all(set(r) == {"prompt"} and r["prompt"] for r in rows)
    info = json.loads(Path(paths["task"]).read_text())
    assert info["seed"] == 3
    assert info["counts"] == {"corpus_train": 400, "corpus_test": 20, "sft_train": 120, "sft_test": 30,
                              "rl_prompts_train": 40, "rl_prompts_test": 10}
    assert info["vocab_size"] == len(build_tokenizer())
    sft_scores = gold_score([r["completion"] for r in _read_jsonl(paths["sft_train"])])
    assert info["sft_train_gold"]["mean"] == pytest.approx(statistics.fmean(sft_scores), abs=1e-6)
    assert info["gold_judge"] == "rlhf.tasks.sentiment:gold_judge"
    assert (Path(paths["tokenizer"]) / "tokenizer.json").is_file()


def test_write_task_defaults_are_fast_and_balanced(tmp_path: Path) -> None:
    import time

    start = time.perf_counter()
    paths = write_task(tmp_path / "default")
    elapsed = time.perf_counter() - start
    assert elapsed < 10.0, f"write_task took {elapsed:.1f} s"
    info = json.loads(Path(paths["task"]).read_text())
    assert info["counts"]["corpus_train"] == 20000 and info["counts"]["corpus_test"] == 1000
    assert abs(info["sft_train_gold"]["mean"]) <= 0.1


def test_import_is_light() -> None:
    # DESIGN.md convention 7: importing the task must not pull in transformers or torch.
    import subprocess
    import sys

    code = "import sys, rlhf.tasks; print(any(m in sys.modules for m in ('transformers', 'torch', 'tokenizers')))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=Path(__file__).resolve().parents[2])
    assert out.stdout.strip() == "False"
