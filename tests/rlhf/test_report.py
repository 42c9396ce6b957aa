"""rlhf.commands.report: report.md and its figures from a run directory's files alone (a synthetic run, no training)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from rlhf.commands.report import ReportConfig, frontier_points, run_report, samples_table, split_name, write_report


def _entry(name, gold, kl, reward=0.0, samples=None):
    return {"name": name, "path": f"/x/{name}", "metrics": {
        "gold_score": gold, "gold_score_stderr": 0.01, "kl": kl, "kl_stderr": 0.1 * kl, "reward_score": reward,
        "win_rate_gold": 0.5, "distinct_1": 0.3, "eos_rate": 1.0},
        "samples": samples or [{"prompt": "the movie was", "completion": f"{name} completion .", "gold_score": gold}]}


def _jsonl(path: Path, rows):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))


@pytest.fixture
def run_dir(tmp_path):
    run = tmp_path / "run"
    models = [_entry("sft", 0.0, 0.0), _entry("ppo@10", 0.3, 1.0), _entry("ppo", 0.5, 2.5), _entry("dpo@5", 0.2, 0.5),
              _entry("dpo", 0.35, 1.5)]
    (run / "eval").mkdir(parents=True)
    (run / "eval" / "eval.json").write_text(json.dumps({
        "settings": {"samples_per_prompt": 1, "temperature": 1.0, "top_k": 0, "top_p": 1.0, "max_new_tokens": 24,
                     "seed": 0}, "reference": str(run / "sft"), "num_prompts": 100, "models": models}))
    for stage, steps in (("ppo", 20), ("dpo", 10)):
        (run / stage).mkdir()
        (run / stage / "summary.json").write_text(json.dumps({"steps": steps}))
    _jsonl(run / "ppo" / "metrics.jsonl", [{"step": s, "objective/scores": 0.1 * s, "objective/kl": 0.05 * s}
                                           for s in range(1, 21)])
    _jsonl(run / "dpo" / "metrics.jsonl", [{"step": s, "train/loss": 0.7 - 0.01 * s} for s in range(1, 11)])
    _jsonl(run / "reward" / "metrics.jsonl", [{"step": 0, "eval/accuracy": 0.5},
                                              {"step": 5, "train/loss": 0.6, "train/accuracy": 0.7},
                                              {"step": 10, "eval/accuracy": 0.8, "train/loss": 0.5}])
    (run / "reward" / "summary.json").write_text(json.dumps({"eval_accuracy": 0.8}))
    (run / "prefs").mkdir()
    (run / "prefs" / "stats.json").write_text(json.dumps({"test": {"bayes_optimal_accuracy": 0.9}}))
    (run / "pipeline.json").write_text(json.dumps({"stages": [{"name": "task", "status": "ran", "seconds": 1.0}],
                                                   "seconds": 1.0}))
    return run


def test_split_name():
    assert split_name("ppo@40") == ("ppo", 40) and split_name("ppo") == ("ppo", None)
    assert split_name("my@model") == ("my@model", None)


def test_frontier_points_start_at_sft_and_follow_training_order(run_dir):
    data = json.loads((run_dir / "eval" / "eval.json").read_text())
    points = frontier_points(data, run_dir)
    assert list(points) == ["ppo", "dpo"]
    assert [(p["name"], p["step"]) for p in points["ppo"]] == [("sft", 0), ("ppo@10", 10), ("ppo", 20)]
    assert [(p["kl"], p["gold"]) for p in points["dpo"]] == [(0.0, 0.0), (0.5, 0.2), (1.5, 0.35)]


def test_report_renders_with_figures_that_exist(run_dir):
    out = run_report(ReportConfig(run_dir=str(run_dir)))
    assert out == run_dir / "report.md"
    text = out.read_text()
    figures = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text)
    assert set(figures) == {"figures/frontier.png", "figures/reward_accuracy.png", "figures/curves_ppo.png",
                            "figures/curves_dpo.png", "figures/curves_reward.png"}
    for f in figures:
        png = run_dir / f
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", f
    # the frontier's numbers, the final-model table (no intermediate models), the ceiling, the samples
    assert "| ppo | 20 | ppo | 2.500 ± 0.250 | +0.500 ± 0.010 | +0.000 |" in text
    evaluation = text.split("## Evaluation")[1].split("##")[0]
    assert "| ppo |" in evaluation and "ppo@10" not in evaluation
    assert "Bayes-optimal ceiling of the simulated annotators 0.900" in text and "89%" in text
    assert "| the movie was | sft completion . (+0.00) | ppo completion . (+0.50) | dpo completion . (+0.35) |" in text
    assert "Pearson with gold" not in text  # the fixture's reward summary has no correlations


def test_reward_section_gives_the_gold_and_utility_correlations(run_dir):
    (run_dir / "reward" / "summary.json").write_text(json.dumps(
        {"eval_accuracy": 0.8, "eval_gold_pearson": 0.93, "eval_utility_pearson": 0.97}))
    (run_dir / "prefs" / "stats.json").write_text(json.dumps(
        {"test": {"bayes_optimal_accuracy": 0.9}, "gold_eval": {"samples": 200, "utility_gold_pearson": 0.917}}))
    text = run_report(ReportConfig(run_dir=str(run_dir))).read_text()
    assert ("Pearson with gold on 200 fresh samples: 0.930; with the annotators' utility: 0.970 (the annotators' "
            "utility itself has 0.917 with gold on these samples") in text


def test_report_of_a_partial_run_still_renders(tmp_path):
    run = tmp_path / "partial"
    _jsonl(run / "sft" / "metrics.jsonl", [{"step": 1, "train/loss": 2.0}, {"step": 2, "train/loss": 1.5}])
    text = write_report(run).read_text()
    assert "No eval/eval.json" in text and "figures/curves_sft.png" in text
    assert (run / "figures" / "curves_sft.png").is_file()


def test_samples_table_escapes_pipes():
    data = {"models": [_entry("sft", 0.1, 0.0, samples=[{"prompt": "a | b", "completion": "", "gold_score": 0.1}])]}
    assert samples_table(data, ["sft", "ppo"], 3).splitlines()[2] == "| a \\| b | (empty) (+0.10) |"


def test_report_needs_a_run_dir(tmp_path):
    from rl_core.infra.config import UserError

    with pytest.raises(UserError, match="give the run directory"):
        run_report(ReportConfig())
    with pytest.raises(UserError, match="does not exist"):
        run_report(ReportConfig(run_dir=str(tmp_path / "nope")))


def _pt(step, gold, grammatical, kl=None):
    return {"name": "sft" if step == 0 else f"ppo@{step}", "step": step, "kl": step / 10 if kl is None else kl,
            "gold": gold, "grammatical": grammatical}


def test_fluency_trade_point_is_the_first_checkpoint_that_buys_gold_with_grammar():
    from rlhf.commands.report import FLUENCY_DROP, fluency_trade_point

    sft = _pt(0, 0.0, 0.80)
    # within the tolerance, then a drop without a gold gain (not a trade), then the trade, then a worse one
    pts = [sft, _pt(10, 0.2, 0.80 - FLUENCY_DROP / 2), _pt(20, -0.1, 0.60), _pt(30, 0.4, 0.70), _pt(40, 0.6, 0.30)]
    assert fluency_trade_point(pts)["step"] == 30
    assert fluency_trade_point([sft, _pt(10, 0.3, 0.79), _pt(20, 0.5, 0.82)]) is None
    assert fluency_trade_point([_pt(0, 0.0, None), _pt(10, 0.5, 0.1)]) is None  # no grammar check: no verdict


def test_report_marks_where_a_method_trades_fluency(tmp_path):
    run = tmp_path / "run"
    models = [_entry("sft", 0.0, 0.0), _entry("ppo@10", 0.3, 1.0), _entry("ppo", 0.5, 2.5),
              _entry("dpo", 0.35, 1.5)]
    grammar = {"sft": 0.8, "ppo@10": 0.78, "ppo": 0.4, "dpo": 0.81}
    for m in models:
        m["metrics"]["grammatical"] = grammar[m["name"]]
    (run / "eval").mkdir(parents=True)
    (run / "eval" / "eval.json").write_text(json.dumps({"settings": {}, "num_prompts": 10, "models": models}))
    text = write_report(run).read_text()
    assert "PPO: trades fluency for score from step" in text
    assert "DPO: keeps its grammatical fraction" in text
    assert "(trades fluency from here)" in text and (run / "figures" / "frontier.png").is_file()
