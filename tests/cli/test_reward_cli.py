"""Tier (c): `rlhf preferences`, `rlhf reward` and `rlhf score` end to end, in-process, on a tiny task and model."""

import json

import pytest

from cli.main import main


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    """Task files (tiny counts), a tiny LM, then `rlhf preferences` and `rlhf reward` through the CLI."""
    from rlhf.models import build_tiny_lm, save_model
    from rlhf.tasks.sentiment import build_tokenizer, write_task

    root = tmp_path_factory.mktemp("cli_reward")
    task = root / "task"
    write_task(task, seed=0, n_corpus=20, n_sft_train=24, n_sft_test=10, n_rl_train=4, n_rl_test=6)
    tok = build_tokenizer()
    save_model(build_tiny_lm(tok, "llama", hidden_size=32, num_layers=1, num_heads=2, intermediate_size=64, seed=0),
               tok, root / "lm")
    assert main(["preferences", "--model", str(root / "lm"), "--output_dir", str(root / "prefs"),
                 "--train_prompts", str(task / "sft_train.jsonl"), "--test_prompts", str(task / "sft_test.jsonl"),
                 "--gold_eval_prompts", str(task / "rl_prompts_test.jsonl"), "--max_new_tokens", "8",
                 "--completions_per_prompt", "2", "--tau", "0.15"]) == 0
    yaml = root / "reward.yaml"
    yaml.write_text(f"model: {root / 'lm'}\ntrain_data: {root / 'prefs' / 'train.jsonl'}\n"
                    f"eval_data: {root / 'prefs' / 'test.jsonl'}\n"
                    f"gold_eval_data: {root / 'prefs' / 'gold_eval.jsonl'}\n"
                    "batch_size: 8\nmax_steps: 4\nlog_every: 2\ntensorboard: false\n")
    assert main(["reward", "--config", str(yaml), "--output_dir", str(root / "rm"), "--lr", "2e-3"]) == 0
    return root


def test_preferences_and_reward_outputs(chain):
    prefs = chain / "prefs"
    stats = json.loads((prefs / "stats.json").read_text())
    assert stats["tau"] == 0.15 and 0.5 <= stats["test"]["bayes_optimal_accuracy"] <= 1.0
    assert (prefs / "config.yaml").is_file() and (prefs / "gold_eval.jsonl").is_file()
    rm = chain / "rm"
    summary = json.loads((rm / "summary.json").read_text())
    assert summary["stage"] == "reward" and summary["steps"] == 4
    assert "eval_accuracy" in summary and "eval_gold_pearson" in summary and "eval_bayes_accuracy" in summary
    config = json.loads((rm / "config.json").read_text())
    assert len(config["id2label"]) == 1  # num_labels=1
    assert config["architectures"] == ["LlamaForSequenceClassification"]
    assert "lr: 0.002" in (rm / "config.yaml").read_text()


def test_score_one_pair_prints_the_score(chain, capsys):
    from rlhf.reward_model import RewardModel

    argv = ["score", "--reward_model", str(chain / "rm"), "--prompt", "the movie was", "--response", "great ."]
    assert main(argv) == 0
    printed = float(capsys.readouterr().out.strip())
    expect = RewardModel.from_pretrained(str(chain / "rm")).score(["the movie was"], ["great ."])[0]
    assert printed == pytest.approx(expect, abs=1e-6)


def test_score_a_file_to_a_file_and_to_stdout(chain, tmp_path, capsys):
    from rlhf.reward_model import RewardModel

    rows = [{"prompt": "the movie was", "response": "great ."},
            {"prompt": "i thought the plot", "response": "was bad ."}]
    src = tmp_path / "in.jsonl"
    src.write_text("".join(json.dumps(r) + "\n" for r in rows))
    out = tmp_path / "out.jsonl"
    assert main(["score", "--reward_model", str(chain / "rm"), "--input", str(src), "--output", str(out)]) == 0
    scored = [json.loads(x) for x in out.read_text().splitlines()]
    expect = RewardModel.from_pretrained(str(chain / "rm")).score([r["prompt"] for r in rows],
                                                                  [r["response"] for r in rows])
    assert [r["score"] for r in scored] == pytest.approx(expect, abs=1e-6)
    assert [r["response"] for r in scored] == [r["response"] for r in rows]
    # `rlhf generate` rows ({prompt, completion}) work too, and stdout is the default
    gen = tmp_path / "gen.jsonl"
    gen.write_text("".join(json.dumps({"prompt": r["prompt"], "completion": r["response"]}) + "\n" for r in rows))
    capsys.readouterr()
    assert main(["score", "--reward_model", str(chain / "rm"), "--input", str(gen)]) == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert [r["score"] for r in lines] == pytest.approx(expect, abs=1e-6) and "completion" in lines[0]


@pytest.mark.parametrize("argv,message", [
    (["score"], "give --prompt and --response, or --input"),
    (["score", "--prompt", "the movie was"], "--prompt and --response go together"),
    (["score", "--prompt", "a", "--response", "b", "--input", "x.jsonl"], "not both"),
    (["score", "--reward_model", "/nonexistent/rm", "--prompt", "a", "--response", "b"], "no such directory"),
    (["reward", "--center_coef", "-1"], "center_coef must be >= 0"),
    (["preferences", "--tau", "0"], "tau must be > 0"),
])
def test_user_errors_are_one_line_exit_2(argv, message, capsys, tmp_path):
    argv = argv + (["--output_dir", str(tmp_path / "o")] if argv[0] != "score" else [])
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("error: ") and message in err[-1]


def test_bad_pair_row_and_lm_dir_as_reward_model(chain, tmp_path, capsys):
    bad = tmp_path / "bad.jsonl"
    bad.write_text(json.dumps({"prompt": "a", "chosen": "great .", "rejected": "great ."}) + "\n")
    assert main(["reward", "--model", str(chain / "lm"), "--train_data", str(bad), "--eval_data", "null",
                 "--output_dir", str(tmp_path / "r"), "--tensorboard", "false"]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert f"{bad} line 1: field 'rejected' is identical to 'chosen'" in err
    assert main(["score", "--reward_model", str(chain / "lm"), "--prompt", "a", "--response", "b"]) == 2
    assert "is not a reward model" in capsys.readouterr().err
