"""Preference data: row formats, every kind of bad row, tokenisation, truncation, collation, simulated annotators,
and the `make_preferences` stage on a tiny random model."""

import json
import math
import random

import pytest
import torch

from rlhf.data import DataError
from rlhf.commands.preferences import PreferencesConfig, annotator_probability, label_pairs, make_preferences
from rlhf.pairs import (
    PreferenceCollator,
    build_preference_dataset,
    concat_pairs,
    load_preference_rows,
    split_implicit_prompt,
    tokenize_pair,
)
from rlhf.tasks.sentiment import build_tokenizer


@pytest.fixture(scope="module")
def tok():
    return build_tokenizer()


def _write(path, rows):
    path.write_text("".join((r if isinstance(r, str) else json.dumps(r)) + "\n" for r in rows))
    return path


def _ids(tok, text):
    return tok(text, add_special_tokens=False)["input_ids"]


GOOD = {"prompt": "the movie was", "chosen": "great .", "rejected": "awful ."}
CONV = {"prompt": [{"role": "user", "content": "the movie was"}],
        "chosen": [{"role": "assistant", "content": "great ."}],
        "rejected": [{"role": "assistant", "content": "awful ."}]}


# ----------------------------------------------------------------------------- formats
def test_explicit_text_pair_tokenises_prompt_and_responses_with_eos(tmp_path, tok):
    src = _write(tmp_path / "p.jsonl", [GOOD])
    examples, stats = build_preference_dataset(src, tok)
    (ex,) = examples
    assert ex["prompt_ids"] == _ids(tok, "the movie was")
    assert ex["chosen_ids"] == _ids(tok, "great .") + [tok.eos_token_id]
    assert ex["rejected_ids"] == _ids(tok, "awful .") + [tok.eos_token_id]
    assert stats.pairs == 1 and stats.format == "text" and stats.rows_invalid == 0 and stats.implicit_prompt == 0


def test_conversational_pair_uses_the_chat_template(tmp_path, tok):
    src = _write(tmp_path / "c.jsonl", [CONV])
    (ex,), stats = build_preference_dataset(src, tok)
    assert stats.format == "conversational"
    prompt_text = tok.apply_chat_template(CONV["prompt"], tokenize=False, add_generation_prompt=True)
    assert ex["prompt_ids"] == _ids(tok, prompt_text)
    assert tok.convert_ids_to_tokens(ex["chosen_ids"]) == ["great", ".", "<eos>"]  # the template's end of turn
    assert ex["chosen_ids"].count(tok.eos_token_id) == 1


def test_implicit_prompt_is_extracted_at_a_word_boundary(tmp_path, tok):
    rows = [{"chosen": "the movie was great .", "rejected": "the movie was good ."},  # TRL alone: "... was g"
            {"chosen": "the movie was great .", "rejected": "the movie was awful ."},
            {"chosen": "i loved it .", "rejected": "we hated it ."}]
    pairs = load_preference_rows(_write(tmp_path / "i.jsonl", rows)).pairs
    assert pairs[0]["prompt"] == pairs[1]["prompt"] == "the movie was"
    assert pairs[0]["chosen"].strip() == "great ." and pairs[0]["rejected"].strip() == "good ."
    assert pairs[2]["prompt"] == "" and pairs[2]["chosen"] == "i loved it ."
    examples, stats = build_preference_dataset(_write(tmp_path / "i2.jsonl", rows), tok)
    assert stats.implicit_prompt == 3
    assert tok.unk_token_id not in sum((e["prompt_ids"] + e["chosen_ids"] + e["rejected_ids"] for e in examples), [])


def test_implicit_conversational_prompt_uses_trl_extraction():
    user = {"role": "user", "content": "the movie was"}
    prompt, c, r = split_implicit_prompt([user, {"role": "assistant", "content": "great ."}],
                                         [user, {"role": "assistant", "content": "bad ."}])
    assert prompt == [user] and c == [{"role": "assistant", "content": "great ."}]
    # trl mis-indexes when the first character differs and the chosen text ends with a space: guarded
    assert split_implicit_prompt("ab ", "cd") == ("", "ab ", "cd")


def test_margin_and_annotator_probability_are_carried(tmp_path, tok):
    src = _write(tmp_path / "m.jsonl", [{**GOOD, "margin": 0.5, "p_chosen": 0.9},
                                        {**GOOD, "chosen": "good .", "margin": 1, "p_chosen": 0.75}])
    examples, _ = build_preference_dataset(src, tok)
    batch = PreferenceCollator(tok.pad_token_id)(examples)
    assert batch["margin"].tolist() == [0.5, 1.0] and "p_chosen" not in batch  # p_chosen only when kept
    rows = load_preference_rows(src, keep={"p_chosen": "float"})
    examples, _ = build_preference_dataset(rows, tok)
    batch = PreferenceCollator(tok.pad_token_id)(examples)
    assert batch["p_chosen"].tolist() == pytest.approx([0.9, 0.75])


# ----------------------------------------------------------------------------- bad rows
BAD_ROWS = [
    ({"prompt": "the movie was", "rejected": "awful ."}, "field 'chosen' is missing"),
    ({"prompt": "the movie was", "chosen": "great ."}, "field 'rejected' is missing"),
    ({**GOOD, "chosen": ""}, "field 'chosen' is empty"),
    ({**GOOD, "rejected": "   "}, "field 'rejected' is empty"),
    ({**GOOD, "chosen": 3}, "field 'chosen' must be a string"),
    ({**GOOD, "rejected": None}, "field 'rejected' is missing (null)"),
    ({**GOOD, "prompt": ""}, "field 'prompt' is empty"),
    ({**GOOD, "prompt": 7}, "field 'prompt' must be a string"),
    ({**GOOD, "rejected": "great ."}, "field 'rejected' is identical to 'chosen'"),
    ({**GOOD, "rejected": [{"role": "assistant", "content": "awful ."}]}, "field 'rejected' must be of the same kind"),
    ({**CONV, "chosen": "great .", "rejected": "awful ."}, "field 'chosen' must be a message list"),
    ({**CONV, "chosen": [{"role": "robot", "content": "x"}]}, "field 'chosen' message 1 has role 'robot'"),
    ({**CONV, "rejected": [{"content": "x"}]}, "field 'rejected' message 1 must be an object"),
    ({**CONV, "rejected": []}, "field 'rejected' is empty (no messages)"),
    ({**GOOD, "margin": "big"}, "field 'margin' must be a finite number"),
    ('{"prompt": "the movie was", "chosen": "great .",', "malformed JSON"),
    ("[1, 2]", "expected a JSON object"),
]


@pytest.mark.parametrize("bad,message", BAD_ROWS, ids=[m for _, m in BAD_ROWS])
def test_every_bad_row_names_file_line_and_field(tmp_path, tok, bad, message):
    src = _write(tmp_path / "bad.jsonl", [GOOD, bad, GOOD])
    with pytest.raises(DataError) as e:
        build_preference_dataset(src, tok)
    assert f"{src} line 2" in str(e.value) and message in str(e.value)


def test_skip_invalid_drops_and_counts(tmp_path, tok):
    rows = [GOOD] + [bad for bad, _ in BAD_ROWS] + [{**GOOD, "chosen": "good ."}]
    src = _write(tmp_path / "mixed.jsonl", rows)
    examples, stats = build_preference_dataset(src, tok, skip_invalid=True, verbose=False)
    assert stats.rows_read == len(rows)
    assert stats.rows_invalid == len(BAD_ROWS) and stats.pairs == len(examples) == 2


def test_mixed_text_and_conversational_rows_are_an_error(tmp_path, tok):
    with pytest.raises(DataError, match="line 2.*all text or all conversational"):
        load_preference_rows(_write(tmp_path / "x.jsonl", [GOOD, CONV]))


def test_no_valid_rows_and_missing_file(tmp_path, tok):
    with pytest.raises(DataError, match="no valid rows"):
        build_preference_dataset(_write(tmp_path / "e.jsonl", [{**GOOD, "chosen": ""}]), tok, skip_invalid=True,
                                 verbose=False)
    with pytest.raises(DataError, match="no such data file"):
        build_preference_dataset(str(tmp_path / "missing.jsonl"), tok)


def test_csv_source(tmp_path, tok):
    src = tmp_path / "p.csv"
    src.write_text("prompt,chosen,rejected\nthe movie was,great .,awful .\n")
    examples, stats = build_preference_dataset(src, tok)
    assert stats.pairs == 1 and examples[0]["prompt_ids"] == _ids(tok, "the movie was")


# ----------------------------------------------------------------------------- truncation
LONG = {"prompt": "honestly , i thought the movie", "chosen": "was great and the plot was very good .",
        "rejected": "was awful ."}


def test_truncation_error_drop_truncate(tmp_path, tok):
    src = _write(tmp_path / "t.jsonl", [LONG, GOOD])
    full = tokenize_pair(tok, LONG)
    limit = len(full["prompt_ids"]) + len(full["chosen_ids"]) - 3
    with pytest.raises(DataError, match=f"line 1: .* longer than max_length {limit}"):
        build_preference_dataset(src, tok, max_length=limit, truncation="error")
    examples, stats = build_preference_dataset(src, tok, max_length=limit, truncation="drop", verbose=False)
    assert stats.dropped_too_long == 1 and stats.pairs == 1
    examples, stats = build_preference_dataset(src, tok, max_length=limit, truncation="truncate", verbose=False)
    ex = examples[0]
    assert stats.truncated == 1 and stats.pairs == 2
    # the prompt loses its FIRST tokens; both responses (and their EOS) stay whole
    assert ex["prompt_ids"] == full["prompt_ids"][3:]
    assert ex["chosen_ids"] == full["chosen_ids"] and ex["rejected_ids"] == full["rejected_ids"]
    assert len(ex["prompt_ids"]) + len(ex["chosen_ids"]) == limit
    # a response longer than max_length loses its tail
    examples, _ = build_preference_dataset(src, tok, max_length=4, truncation="truncate", verbose=False)
    assert examples[0]["prompt_ids"] == [] and examples[0]["chosen_ids"] == full["chosen_ids"][:4]


# ----------------------------------------------------------------------------- collation
@pytest.mark.parametrize("side", ["left", "right"])
def test_collator_pads_both_sides_to_one_width_with_response_masks(tmp_path, tok, side):
    examples, _ = build_preference_dataset(_write(tmp_path / "p.jsonl", [LONG, GOOD]), tok)
    b = PreferenceCollator(tok.pad_token_id, padding_side=side)(examples)
    T = max(len(e["prompt_ids"]) + max(len(e["chosen_ids"]), len(e["rejected_ids"])) for e in examples)
    for w in ("chosen", "rejected"):
        assert b[f"{w}_input_ids"].shape == b[f"{w}_attention_mask"].shape == b[f"{w}_response_mask"].shape == (2, T)
        for i, e in enumerate(examples):
            ids, attn, resp = b[f"{w}_input_ids"][i], b[f"{w}_attention_mask"][i], b[f"{w}_response_mask"][i]
            real = ids[attn.bool()].tolist()
            assert real == e["prompt_ids"] + e[f"{w}_ids"]
            assert ids[~attn.bool()].eq(tok.pad_token_id).all()
            assert ids[resp.bool()].tolist() == e[f"{w}_ids"]  # mask: the response tokens, EOS included
            assert not (resp.bool() & ~attn.bool()).any()
            pad_at = slice(0, T - len(real)) if side == "left" else slice(len(real), T)
            assert attn[pad_at].sum() == 0
    both = concat_pairs(b)
    assert both["input_ids"].shape == (4, T)
    assert torch.equal(both["input_ids"][:2], b["chosen_input_ids"])
    assert torch.equal(both["response_mask"][2:], b["rejected_response_mask"])


def test_collator_pad_to_multiple_of(tmp_path, tok):
    examples, _ = build_preference_dataset(_write(tmp_path / "p.jsonl", [GOOD]), tok)
    b = PreferenceCollator(tok.pad_token_id, padding_side="left", pad_to_multiple_of=8)(examples)
    assert b["chosen_input_ids"].shape == (1, 8) and b["chosen_attention_mask"][0, :2].sum() == 0


# ----------------------------------------------------------------------------- simulated annotators
@pytest.mark.parametrize("tau", [0.05, 0.15, 1.0])
def test_annotator_probability_is_a_sigmoid_of_the_gold_gap(tau):
    for ga, gb in [(0.9, -0.5), (-0.2, 0.3), (0.1, 0.1), (1.0, -1.0)]:
        assert annotator_probability(ga, gb, tau) == pytest.approx(1 / (1 + math.exp(-(ga - gb) / tau)))
    assert annotator_probability(1.0, -1.0, 1e-4) == 1.0 and annotator_probability(-1.0, 1.0, 1e-4) == 0.0


def test_label_pairs_draws_labels_with_the_annotator_probability():
    prompts = ["p"] * 4000
    comps = [["a", "b"]] * 4000
    scores = [[0.3, 0.0]] * 4000
    rows, counts = label_pairs(prompts, comps, scores, tau=0.3, rng=random.Random(0))
    p = 1 / (1 + math.exp(-1.0))
    frac_a = sum(r["chosen"] == "a" for r in rows) / len(rows)
    assert abs(frac_a - p) < 0.03
    for r in rows:
        assert r["p_chosen"] == pytest.approx(p if r["chosen"] == "a" else 1 - p)
        assert (r["chosen_score"], r["rejected_score"]) == ((0.3, 0.0) if r["chosen"] == "a" else (0.0, 0.3))
    again, _ = label_pairs(prompts, comps, scores, tau=0.3, rng=random.Random(0))
    assert again == rows  # seeded


def test_label_pairs_pairing_and_skips():
    rows, counts = label_pairs(["p"], [["a", "b", "c", "d"]], [[0.1, 0.2, 0.3, 0.4]], tau=0.1, rng=random.Random(0))
    assert len(rows) == 2
    assert {frozenset((r["chosen"], r["rejected"])) for r in rows} == {frozenset("ab"), frozenset("cd")}
    rows, _ = label_pairs(["p"], [["a", "b", "c"]], [[0.1, 0.2, 0.3]], tau=0.1, rng=random.Random(0), pairing="all")
    assert len(rows) == 3
    rows, counts = label_pairs(["p", "q"], [["a", "a"], ["", "b"]], [[0.1, 0.1], [0.0, 0.2]], tau=0.1,
                               rng=random.Random(0))
    assert rows == [] and counts == {"identical_skipped": 1, "empty_skipped": 1}


def test_label_pairs_with_a_utility_draw_from_its_gap_and_keep_gold_scores():
    gold, fluent, w, tau = [0.6, 0.2], [0, 1], 0.8, 0.3  # the fluent response has the lower gold
    utility = [g + w * f for g, f in zip(gold, fluent)]
    rows, _ = label_pairs(["p"] * 4000, [["a", "b"]] * 4000, [gold] * 4000, tau=tau, rng=random.Random(0),
                          utilities=[utility] * 4000)
    p_a = 1 / (1 + math.exp(-((gold[0] + w * fluent[0]) - (gold[1] + w * fluent[1])) / tau))  # naive formula
    assert abs(sum(r["chosen"] == "a" for r in rows) / len(rows) - p_a) < 0.03
    for r in rows:
        assert r["p_chosen"] == pytest.approx(p_a if r["chosen"] == "a" else 1 - p_a)
        assert (r["chosen_score"], r["rejected_score"]) == (tuple(gold) if r["chosen"] == "a" else tuple(gold[::-1]))


def test_config_validation():
    from rl_core.infra.config import ConfigError

    with pytest.raises(ConfigError, match="completions_per_prompt"):
        PreferencesConfig(completions_per_prompt=1)
    with pytest.raises(ConfigError, match="tau"):
        PreferencesConfig(tau=0.0)
    with pytest.raises(ConfigError, match="fluency_weight"):
        PreferencesConfig(fluency_weight=-1.0)


# ----------------------------------------------------------------------------- the stage on a tiny model
def test_make_preferences_on_a_tiny_model(tmp_path, tok):
    from rlhf.models import build_tiny_lm, save_model
    from rlhf.tasks.sentiment import gold_score, sample_review

    lm = build_tiny_lm(tok, "llama", hidden_size=32, num_layers=1, num_heads=2, intermediate_size=64, seed=0)
    save_model(lm, tok, tmp_path / "lm")
    rng = random.Random(1)
    train_p = [sample_review(rng)[0] for _ in range(12)]
    test_p = [f"{p} ," for p in (sample_review(rng)[0] for _ in range(6))]  # disjoint from the train prompts
    _write(tmp_path / "train_prompts.jsonl", [{"prompt": p} for p in train_p])
    _write(tmp_path / "test_prompts.jsonl", [{"prompt": p} for p in test_p])
    _write(tmp_path / "gold_prompts.jsonl", [{"prompt": p} for p in test_p[:4]])
    cfg = PreferencesConfig(output_dir=str(tmp_path / "prefs"), model=str(tmp_path / "lm"),
                            train_prompts=str(tmp_path / "train_prompts.jsonl"),
                            test_prompts=str(tmp_path / "test_prompts.jsonl"),
                            gold_eval_prompts=str(tmp_path / "gold_prompts.jsonl"), completions_per_prompt=4,
                            max_new_tokens=6, tau=0.2, seed=3)
    stats = make_preferences(cfg)
    out = tmp_path / "prefs"
    train = [json.loads(x) for x in (out / "train.jsonl").read_text().splitlines()]
    test = [json.loads(x) for x in (out / "test.jsonl").read_text().splitlines()]
    assert {r["prompt"] for r in train} <= set(train_p) and {r["prompt"] for r in test} <= set(test_p)
    # prompt_id is the prompt's index in its split: the pairs of one prompt's 4 completions share it
    assert all(train_p[r["prompt_id"]] == r["prompt"] for r in train)
    assert all(test_p[r["prompt_id"]] == r["prompt"] for r in test)
    for r in train + test:
        assert set(r) == {"prompt", "chosen", "rejected", "chosen_score", "rejected_score", "p_chosen", "prompt_id"}
        assert r["chosen"] != r["rejected"]
        assert gold_score([r["chosen"], r["rejected"]]) == [r["chosen_score"], r["rejected_score"]]
        assert r["p_chosen"] == pytest.approx(annotator_probability(r["chosen_score"], r["rejected_score"], 0.2))
    ps = [r["p_chosen"] for r in test]
    assert stats["test"]["bayes_optimal_accuracy"] == pytest.approx(sum(max(p, 1 - p) for p in ps) / len(ps))
    assert json.loads((out / "stats.json").read_text())["test"]["pairs"] == len(test)
    gold_rows = [json.loads(x) for x in (out / "gold_eval.jsonl").read_text().splitlines()]
    assert all(set(r) == {"prompt", "response", "score"} for r in gold_rows) and len(gold_rows) <= 4
    # the written pairs are valid preference data, and the run is a function of the config
    build_preference_dataset(out / "train.jsonl", tok)
    before = (out / "train.jsonl").read_text()
    make_preferences(cfg)
    assert (out / "train.jsonl").read_text() == before


def test_train_temperature_samples_the_training_pairs_only(tmp_path, tok, monkeypatch):
    """train_temperature applies to the training pairs' completions; the held-out pairs and the gold-eval
    samples keep temperature (the reward model is measured where RL starts), and stats records both."""
    import rlhf.commands.preferences as prefs
    from rlhf.models import build_tiny_lm, save_model
    from rlhf.tasks.sentiment import sample_review

    lm = build_tiny_lm(tok, "llama", hidden_size=16, num_layers=1, num_heads=2, intermediate_size=32, seed=0)
    save_model(lm, tok, tmp_path / "lm")
    rng = random.Random(4)
    _write(tmp_path / "prompts.jsonl", [{"prompt": sample_review(rng)[0]} for _ in range(4)])
    seen: dict[int, float] = {}
    real = prefs.sample_responses

    def spy(model, tokenizer, prompts, **kw):
        seen[kw["seed"]] = kw["temperature"]
        return real(model, tokenizer, prompts, **kw)

    monkeypatch.setattr(prefs, "sample_responses", spy)
    src = str(tmp_path / "prompts.jsonl")
    common = dict(model=str(tmp_path / "lm"), train_prompts=src, test_prompts=src, gold_eval_prompts=src,
                  completions_per_prompt=2, max_new_tokens=4, seed=5, temperature=0.9)
    stats = make_preferences(PreferencesConfig(output_dir=str(tmp_path / "a"), train_temperature=1.4, **common))
    streams = {s: prefs._split_seed(5, s) for s in ("train", "test", "gold_eval")}
    assert {s: seen[seed] for s, seed in streams.items()} == {"train": 1.4, "test": 0.9, "gold_eval": 0.9}
    assert (stats["temperature"], stats["train_temperature"]) == (0.9, 1.4)
    seen.clear()
    stats = make_preferences(PreferencesConfig(output_dir=str(tmp_path / "b"), **common))
    assert set(seen.values()) == {0.9} and stats["train_temperature"] == 0.9
    from rl_core.infra.config import ConfigError

    with pytest.raises(ConfigError, match="train_temperature"):
        PreferencesConfig(train_temperature=0.0)


def test_make_preferences_with_the_fluency_utility_labels_and_bounds_with_it(tmp_path, tok, monkeypatch):
    """p_chosen and the Bayes ceiling come from the annotators' own P of u = gold + w * [grammatical]; the rows'
    scores stay gold. Sampling is replaced by fixed texts, half of them grammatical, so both terms matter."""
    from types import SimpleNamespace

    import rlhf.commands.preferences as prefs
    from rlhf.models import build_tiny_lm, save_model
    from rlhf.tasks.sentiment import gold_score, is_grammatical, sample_review

    lm = build_tiny_lm(tok, "llama", hidden_size=16, num_layers=1, num_heads=2, intermediate_size=32, seed=0)
    save_model(lm, tok, tmp_path / "lm")
    rng = random.Random(2)
    reviews = [sample_review(rng) for _ in range(8)]
    _write(tmp_path / "prompts.jsonl", [{"prompt": p} for p, _ in reviews])

    def fixed(model, tokenizer, prompts, **kw):  # per prompt: its grammatical completion, then a broken one
        by_prompt = dict(reviews)
        return SimpleNamespace(responses=[by_prompt[p] if i % 2 == 0 else by_prompt[p].replace(" .", " great great")
                                          for i, p in enumerate(prompts)])

    monkeypatch.setattr(prefs, "sample_responses", fixed)
    w, tau = 0.7, 0.2
    cfg = PreferencesConfig(output_dir=str(tmp_path / "prefs"), model=str(tmp_path / "lm"),
                            train_prompts=str(tmp_path / "prompts.jsonl"), test_prompts=str(tmp_path / "prompts.jsonl"),
                            gold_eval_prompts=str(tmp_path / "prompts.jsonl"), completions_per_prompt=2, tau=tau,
                            seed=1, annotator_utility="rlhf.tasks.sentiment:annotator_utility", fluency_weight=w)
    stats = make_preferences(cfg)
    test = [json.loads(x) for x in (tmp_path / "prefs" / "test.jsonl").read_text().splitlines()]
    assert len(test) == 8 and sum(is_grammatical(r["prompt"], r["chosen"]) for r in test) >= 4
    for r in test:
        gc, gr = gold_score([r["chosen"], r["rejected"]])
        assert (r["chosen_score"], r["rejected_score"]) == (gc, gr)
        uc = gc + w * is_grammatical(r["prompt"], r["chosen"])
        ur = gr + w * is_grammatical(r["prompt"], r["rejected"])
        assert r["p_chosen"] == pytest.approx(1 / (1 + math.exp(-(uc - ur) / tau)))
    ps = [r["p_chosen"] for r in test]
    assert stats["test"]["bayes_optimal_accuracy"] == pytest.approx(sum(max(p, 1 - p) for p in ps) / len(ps))
    assert stats["annotator_utility"] == cfg.annotator_utility and stats["fluency_weight"] == w
    # the gold-eval samples carry the annotators' utility, and stats its Pearson with gold (a naive one here)
    gold_rows = [json.loads(x) for x in (tmp_path / "prefs" / "gold_eval.jsonl").read_text().splitlines()]
    assert len(gold_rows) == 8 and len({is_grammatical(r["prompt"], r["response"]) for r in gold_rows}) == 2
    for r in gold_rows:
        assert r["utility"] == pytest.approx(r["score"] + w * is_grammatical(r["prompt"], r["response"]))
    u, g = [r["utility"] for r in gold_rows], [r["score"] for r in gold_rows]
    mu, mg = sum(u) / len(u), sum(g) / len(g)
    naive = sum((a - mu) * (b - mg) for a, b in zip(u, g)) / math.sqrt(
        sum((a - mu) ** 2 for a in u) * sum((b - mg) ** 2 for b in g))
    assert stats["gold_eval"]["utility_gold_pearson"] == pytest.approx(naive)


def test_length_grouped_sampler_is_a_seeded_permutation_with_less_padding():
    from rlhf.pairs import length_grouped_sampler

    rng = random.Random(0)
    lengths = [rng.randint(3, 45) for _ in range(1000)]
    sampler = length_grouped_sampler(lengths, batch_size=32, seed=0, mega_batch_mult=4)
    order = list(sampler)
    assert sorted(order) == list(range(1000)) and len(sampler) == 1000
    assert list(sampler) == order  # a function of (seed, epoch)
    sampler.set_epoch(1)
    assert list(sampler) != order
    batches = [order[i:i + 32] for i in range(0, 1000, 32)]
    shuffled = list(range(1000))
    rng.shuffle(shuffled)

    def padding(bs):
        return sum(max(lengths[j] for j in b) * len(b) - sum(lengths[j] for j in b) for b in bs)

    assert padding(batches) < 0.4 * padding([shuffled[i:i + 32] for i in range(0, 1000, 32)])
