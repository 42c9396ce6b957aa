"""rlhf.commands.evaluate: the metrics, the sequence-KL estimate against an exact enumeration, and the command's outputs."""

from __future__ import annotations

import itertools
import json
import math

import pytest
import torch

from rlhf.commands.evaluate import EvaluateConfig, distinct_n, mean_stderr, metrics_table, run_evaluate, win_rate
from rlhf.sampling import sample_responses, sequence_kl


# ----------------------------------------------------------------------------- small metrics
def test_distinct_n_counts_unique_ngrams():
    texts = ["a b a b", "a b c"]
    # unigrams: a b a b a b c -> 3 distinct of 7; bigrams: ab ba ab | ab bc -> {ab, ba, bc} of 5
    assert distinct_n(texts, 1) == pytest.approx(3 / 7)
    assert distinct_n(texts, 2) == pytest.approx(3 / 5)
    assert distinct_n(["a"], 2) == 0.0 and distinct_n([], 1) == 0.0


def test_win_rate_counts_ties_as_half():
    assert win_rate([1.0, 0.0, 0.5, 2.0], [0.0, 1.0, 0.5, 1.0]) == pytest.approx((1 + 0 + 0.5 + 1) / 4)
    with pytest.raises(ValueError):
        win_rate([1.0], [1.0, 2.0])


def test_mean_stderr():
    m, se = mean_stderr([1.0, 2.0, 3.0, 4.0])
    assert m == 2.5 and se == pytest.approx(math.sqrt(5 / 3) / 2)
    assert mean_stderr([3.0]) == (3.0, 0.0)


def test_metrics_table_columns_and_stderr():
    rows = [{"name": "sft", "metrics": {"gold_score": 0.1, "gold_score_stderr": 0.02, "kl": 0.0, "eos_rate": 1.0}},
            {"name": "ppo", "metrics": {"gold_score": 0.5, "kl": 1.25, "eos_rate": 0.5}}]
    table = metrics_table(rows)
    lines = table.splitlines()
    assert lines[0] == "| model | gold | KL | EOS |"
    assert lines[2] == "| sft | +0.100 ± 0.020 | 0.000 | 1.00 |"
    assert lines[3] == "| ppo | +0.500 | 1.250 | 0.50 |"


# ----------------------------------------------------------------------------- the KL estimate, exactly
def _toy_tokenizer():
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    vocab = {"<pad>": 0, "<eos>": 1, "a": 2, "b": 3}
    backend = Tokenizer(models.WordLevel(vocab=vocab, unk_token="<pad>"))
    backend.pre_tokenizer = pre_tokenizers.WhitespaceSplit()
    return PreTrainedTokenizerFast(tokenizer_object=backend, pad_token="<pad>", eos_token="<eos>")


def _toy_model(tokenizer, seed, scale):
    from rlhf.models import build_tiny_lm

    model = build_tiny_lm(tokenizer, "llama", hidden_size=16, num_layers=1, num_heads=2, intermediate_size=32,
                          max_position_embeddings=16, seed=seed)
    with torch.no_grad():  # sharpen the near-uniform random init so the two models really differ
        model.get_input_embeddings().weight.mul_(scale)
    return model.eval()


def _exact_kl(policy, reference, prompt_ids, vocab_size, eos, horizon):
    """Sum over EVERY response y (stopping at EOS, cut at ``horizon``) of pi(y) [log pi(y) - log ref(y)]."""
    def logp(model, seq):
        ids = torch.tensor([prompt_ids + list(seq)])
        with torch.no_grad():
            lp = torch.log_softmax(model(input_ids=ids).logits[0].double(), -1)
        P = len(prompt_ids)
        return sum(float(lp[P - 1 + t, tok]) for t, tok in enumerate(seq))

    responses = []
    for length in range(1, horizon + 1):
        for seq in itertools.product(range(vocab_size), repeat=length):
            if eos in seq[:-1]:
                continue  # ended earlier
            if length < horizon and seq[-1] != eos:
                continue  # not finished yet: continues to a longer response
            responses.append(seq)
    total, kl = 0.0, 0.0
    for seq in responses:
        lp, lr = logp(policy, seq), logp(reference, seq)
        total += math.exp(lp)
        kl += math.exp(lp) * (lp - lr)
    assert total == pytest.approx(1.0, abs=1e-6), "the enumeration must cover the whole response distribution"
    return kl


@pytest.mark.parametrize("horizon", [2, 3])
def test_sequence_kl_matches_exact_enumeration(horizon):
    tok = _toy_tokenizer()
    policy, reference = _toy_model(tok, 0, 5.0), _toy_model(tok, 1, 5.0)
    prompts = ["a", "b a b"]  # different lengths: left padding must not change a row's log-probs
    exact = [_exact_kl(policy, reference, tok(p, add_special_tokens=False)["input_ids"], len(tok), tok.eos_token_id,
                       horizon) for p in prompts]
    n = 4000
    samples = sample_responses(policy, tok, prompts * n, max_new_tokens=horizon, batch_size=1000, seed=0)
    kl = torch.cat([sequence_kl(policy, reference, r) for r in samples.rollouts]).double()
    assert set(samples.lengths) <= set(range(1, horizon + 1)) and any(samples.ended) and not all(samples.ended)
    for i, exact_i in enumerate(exact):
        est = kl[i::2]
        se = float(est.std() / math.sqrt(len(est)))
        assert exact_i > 8 * se, f"the models should differ clearly (exact {exact_i:.4f}, se {se:.4f})"
        assert abs(float(est.mean()) - exact_i) < 4 * se, (float(est.mean()), exact_i, se)


def test_sequence_kl_is_zero_against_itself():
    tok = _toy_tokenizer()
    model = _toy_model(tok, 0, 5.0)
    samples = sample_responses(model, tok, ["a", "b a"] * 4, max_new_tokens=3, seed=0)
    assert torch.allclose(sequence_kl(model, model, samples.rollouts[0]), torch.zeros(8))


# ----------------------------------------------------------------------------- the command
@pytest.fixture(scope="module")
def model_dirs(tmp_path_factory):
    from rlhf.models import build_tiny_lm, save_model
    from rlhf.tasks.sentiment import build_tokenizer

    root = tmp_path_factory.mktemp("eval_models")
    tok = build_tokenizer()
    dirs = []
    for i, name in enumerate(["ref", "other"]):
        model = build_tiny_lm(tok, "llama", hidden_size=32, num_layers=1, num_heads=2, intermediate_size=64, seed=i)
        with torch.no_grad():  # "other" is sharper, so it clearly differs from the reference
            model.get_input_embeddings().weight.mul_(1.0 + 4.0 * i)
        dirs.append(str(save_model(model, tok, root / name)))
    prompts = root / "prompts.jsonl"
    prompts.write_text("".join(json.dumps({"prompt": p}) + "\n"
                               for p in ["the movie was", "i thought the acting was", "honestly , the plot"]))
    return dirs, str(prompts)


SENTIMENT_JUDGES = dict(gold_judge="rlhf.tasks.sentiment:gold_judge", grammar="rlhf.tasks.sentiment:grammatical_fraction")


def _cfg(tmp_path, model_dirs, **kw):
    dirs, prompts = model_dirs
    # the sentiment task's judges are named, as configs/sentiment/pipeline.yaml does: they are no default
    return EvaluateConfig(output_dir=str(tmp_path / "eval"), models=dirs, names=["ref", "other"], prompts=prompts,
                          samples_per_prompt=2, max_new_tokens=6, batch_size=4, **(SENTIMENT_JUDGES | kw))


def test_run_evaluate_writes_json_table_and_samples(tmp_path, model_dirs, capsys):
    report = run_evaluate(_cfg(tmp_path, model_dirs))
    out = tmp_path / "eval"
    saved = json.loads((out / "eval.json").read_text())
    assert saved["num_prompts"] == 3 and saved["exact_kl"] is True
    ref, other = saved["models"]
    assert [ref["name"], other["name"]] == ["ref", "other"]
    # the reference against itself: identical samples, KL 0, every comparison a tie
    assert ref["metrics"]["kl"] == 0.0 and ref["metrics"]["win_rate_gold"] == 0.5
    assert other["metrics"]["kl"] > 0
    for key in ("gold_score", "gold_score_stderr", "kl_stderr", "distinct_1", "distinct_2", "mean_length",
                "eos_rate", "grammatical"):
        assert math.isfinite(other["metrics"][key]), key
    assert other["metrics"]["n"] == 6 and 1 <= other["metrics"]["mean_length"] <= 6
    # the same prompts are shown for every model (the report's sample table)
    assert [s["prompt"] for s in ref["samples"]] == [s["prompt"] for s in other["samples"]] == \
        ["the movie was", "i thought the acting was", "honestly , the plot"]
    rows = [json.loads(ln) for ln in (out / "samples" / "other.jsonl").read_text().splitlines()]
    assert len(rows) == 6 and {"prompt", "completion", "kl", "gold_score", "eos", "length"} <= set(rows[0])
    assert (out / "eval.md").read_text().startswith("| model | gold |")
    assert "| other |" in capsys.readouterr().out
    assert report["models"][1]["metrics"] == other["metrics"]


def test_run_evaluate_is_seeded_and_resume_reuses_results(tmp_path, model_dirs):
    first = run_evaluate(_cfg(tmp_path, model_dirs))
    again = run_evaluate(_cfg(tmp_path / "b", model_dirs))
    assert [m["metrics"] for m in first["models"]] == [m["metrics"] for m in again["models"]]
    # resume: a result whose settings match is read back, not recomputed (mark it to tell)
    f = tmp_path / "eval" / "models" / "other.json"
    saved = json.loads(f.read_text())
    saved["result"]["metrics"]["marker"] = 1.0
    f.write_text(json.dumps(saved))
    resumed = run_evaluate(_cfg(tmp_path, model_dirs), resume=True)
    assert resumed["models"][1]["metrics"].get("marker") == 1.0
    # different settings: recomputed
    changed = run_evaluate(_cfg(tmp_path, model_dirs, seed=1), resume=True)
    assert "marker" not in changed["models"][1]["metrics"]


def test_evaluate_config_errors():
    from rl_core.infra.config import ConfigError, UserError

    with pytest.raises(ConfigError, match="names"):
        EvaluateConfig(models=["a", "b"], names=["x"])
    with pytest.raises(ConfigError, match="top_p"):
        EvaluateConfig(top_p=0.0)
    with pytest.raises(UserError, match="at least one model"):
        run_evaluate(EvaluateConfig())


def test_evaluate_cli(tmp_path, model_dirs):
    from cli.main import main

    dirs, prompts = model_dirs
    out = tmp_path / "cli_eval"
    assert main(["evaluate", "--models", ",".join(dirs), "--names", "ref,other", "--prompts", prompts,
                 "--max_new_tokens", "4", "--output_dir", str(out), "--threads", "1"]) == 0
    assert len(json.loads((out / "eval.json").read_text())["models"]) == 2
    assert main(["evaluate", "--models", dirs[0], "--output_dir", str(tmp_path / "x")]) == 2  # no prompts: one line


def test_evaluate_cli_user_data_gets_no_task_judge(tmp_path, model_dirs, capsys):
    """A user's prompts are not scored by the sentiment task's gold judge or grammar unless named; the output
    says which judges it used."""
    from cli.main import main

    dirs, prompts = model_dirs
    out = tmp_path / "user_eval"
    assert main(["evaluate", "--models", ",".join(dirs), "--prompts", prompts, "--max_new_tokens", "4",
                 "--output_dir", str(out), "--threads", "1"]) == 0
    assert "evaluate: judges: none" in capsys.readouterr().err
    metrics = json.loads((out / "eval.json").read_text())["models"][1]["metrics"]
    assert not {"gold_score", "grammatical", "win_rate_gold"} & set(metrics) and "kl" in metrics
    assert main(["evaluate", "--models", dirs[0], "--prompts", prompts, "--max_new_tokens", "4", "--output_dir",
                 str(tmp_path / "named"), "--threads", "1", "--gold_judge", SENTIMENT_JUDGES["gold_judge"]]) == 0
    assert f"evaluate: judges: gold {SENTIMENT_JUDGES['gold_judge']}" in capsys.readouterr().err
