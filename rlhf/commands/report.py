"""``rlhf report RUN_DIR``: report.md with tables and PNG figures, drawn only from files in a pipeline run directory.

Inputs (whatever of them exists; a missing piece is skipped with a note, so a partial run still renders)::

    RUN_DIR/eval/eval.json        rlhf evaluate's results: "sft", "<method>@<step>" (intermediate models) and
                                  "<method>" (final models) for method in ppo, dpo, rloo, grpo, kto, orpo, simpo, online_dpo
    RUN_DIR/<stage>/metrics.jsonl each stage's training curves (base, sft, reward and every policy stage)
    RUN_DIR/<stage>/summary.json  steps (where a final model sits on its method's line), reward accuracy
    RUN_DIR/prefs/stats.json      the Bayes-optimal accuracy of the simulated annotators
    RUN_DIR/pipeline.json         per-stage status and wall time (rlhf pipeline)

Outputs: ``RUN_DIR/report.md`` and ``RUN_DIR/figures/*.png`` (matplotlib, Agg backend):

* ``frontier.png``: mean gold score against KL(policy || SFT), each method a line through its checkpoints in
  training order, starting from SFT at KL 0; error bars are one standard error of each estimate; beside it the
  grammatical fraction against the same KL, with the checkpoint where a method starts trading fluency for score
  marked on both panels (see :func:`fluency_trade_point`);
* ``curves_<stage>.png``: training curves per stage from its metrics.jsonl;
* ``reward_accuracy.png``: held-out reward-model accuracy through training against the Bayes-optimal ceiling.

Tables: the evaluation of the final models, the frontier's points, per-stage wall time, sample completions
of SFT and the final policies for the same prompts.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rl_core.infra.config import UserError, check, option
from rl_core.infra.runs import SUMMARY_FILE, atomic_write_text, read_metrics
from rlhf.evaluation import COLUMNS, metrics_table

REPORT_FILE = "report.md"
FIGURES_DIR = "figures"
METHODS = ("ppo", "dpo", "rloo", "grpo", "kto", "orpo", "simpo", "online_dpo")
# A method "trades fluency for score" from the first checkpoint whose grammatical fraction lies this far below
# SFT's while its gold score is above SFT's: a judge that cannot see coherence is being exploited from there on.
# 0.05 is about two standard errors of a 400-sample fraction near 0.6 (sqrt(0.24 / 400) = 0.024).
FLUENCY_DROP = 0.05
# Stages whose training curves are drawn, in pipeline order, and the metrics shown first for each
# (any other numeric metric of the stage follows, up to MAX_PANELS panels).
CURVE_STAGES = ("base", "sft", "reward", "ppo", "dpo", "rloo", "grpo", "kto", "orpo", "simpo", "online_dpo")
PREFERRED = {
    "base": ["train/loss", "eval/loss", "eval/perplexity"],
    "sft": ["train/loss", "eval/loss"],
    "reward": ["train/loss", "train/accuracy", "eval/accuracy", "eval/margin"],
    "dpo": ["train/loss", "eval/loss", "rewards/accuracies", "rewards/margins", "eval/rewards/accuracies",
            "logps/chosen"],
    "ppo": ["objective/scores", "objective/kl", "objective/rlhf_reward", "eval/gold_score", "eval/kl",
            "loss/policy"],
}
MAX_PANELS = 6
SKIP_METRICS = ("step", "epoch")


@dataclass
class ReportConfig:
    run_dir: str = option("", "pipeline run directory (positional: `rlhf report RUN_DIR`)")
    num_samples: int = option(6, "prompts in the table of sample completions")

    def __post_init__(self) -> None:
        check(self.num_samples >= 0, f"num_samples must be >= 0, got {self.num_samples}")


# ----------------------------------------------------------------------------- reading the run directory
def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text()) if path.is_file() else None
    except json.JSONDecodeError:
        return None


def split_name(name: str) -> tuple[str, int | None]:
    """``"ppo@40"`` -> ``("ppo", 40)``; ``"ppo"`` -> ``("ppo", None)`` (the final model)."""
    m = re.fullmatch(r"(.+)@(\d+)", name)
    return (m.group(1), int(m.group(2))) if m else (name, None)


def frontier_points(eval_data: dict[str, Any], run_dir: Path) -> dict[str, list[dict[str, Any]]]:
    """Per method, its points in training order: SFT (step 0, KL 0) first, then checkpoints, then the final model.

    A point is ``{"name", "step", "kl", "kl_stderr", "gold", "gold_stderr", "reward", "grammatical"}``
    (``grammatical`` is None where the evaluation had no grammar check).
    """
    by_name = {m["name"]: m for m in eval_data.get("models", [])}
    sft = by_name.get("sft")

    def point(entry: dict[str, Any], step: int) -> dict[str, Any]:
        m = entry["metrics"]
        return {"name": entry["name"], "step": step, "kl": m.get("kl"), "kl_stderr": m.get("kl_stderr", 0.0),
                "gold": m.get("gold_score"), "gold_stderr": m.get("gold_score_stderr", 0.0),
                "reward": m.get("reward_score"), "grammatical": m.get("grammatical")}

    out: dict[str, list[dict[str, Any]]] = {}
    for method in METHODS:
        pts = []
        for name, entry in by_name.items():
            base, step = split_name(name)
            if base != method:
                continue
            if step is None:  # the final model: its step from the stage's summary
                summary = _read_json(run_dir / method / SUMMARY_FILE) or {}
                step = int(summary.get("steps") or 10**9)
            pts.append(point(entry, step))
        if not pts:
            continue
        pts.sort(key=lambda p: p["step"])
        out[method] = ([point(sft, 0)] if sft is not None else []) + pts
    return out


def fluency_trade_point(pts: list[dict[str, Any]], drop: float = FLUENCY_DROP) -> dict[str, Any] | None:
    """The first point after SFT (``pts[0]``) whose grammatical fraction is more than ``drop`` below SFT's while
    its gold score is above SFT's, or None (never, or no grammar measurements)."""
    if not pts or pts[0].get("grammatical") is None or pts[0].get("gold") is None:
        return None
    g0, gold0 = pts[0]["grammatical"], pts[0]["gold"]
    for p in pts[1:]:
        if p.get("grammatical") is not None and p.get("gold") is not None \
                and p["grammatical"] < g0 - drop and p["gold"] > gold0:
            return p
    return None


# ----------------------------------------------------------------------------- figures
def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_frontier(points: dict[str, list[dict[str, Any]]], path: Path) -> Path:
    """Gold score against KL (left) and, where the evaluation checked grammar, the grammatical fraction against
    the same KL (right); one line per method through its checkpoints, each point labelled by its step, and the
    point where the method starts trading fluency for score (:func:`fluency_trade_point`) ringed in red."""
    plt = _plt()
    fluency = any(p.get("grammatical") is not None for pts in points.values() for p in pts)
    fig, axes = plt.subplots(1, 2 if fluency else 1, figsize=(13 if fluency else 7, 5), dpi=110, squeeze=False)
    ax, ax_g = axes[0][0], (axes[0][1] if fluency else None)
    traded = False
    for method, pts in points.items():
        pts = [p for p in pts if p["kl"] is not None and p["gold"] is not None]
        xs, ys = [p["kl"] for p in pts], [p["gold"] for p in pts]
        line = ax.errorbar(xs, ys, xerr=[p["kl_stderr"] or 0 for p in pts], yerr=[p["gold_stderr"] or 0 for p in pts],
                           marker="o", capsize=2, label=method.upper())
        color = line[0].get_color()
        for p in pts[1:]:
            ax.annotate(str(p["step"]) if split_name(p["name"])[1] is not None else f"{p['step']} (final)",
                        (p["kl"], p["gold"]), textcoords="offset points", xytext=(4, 4), fontsize=7, color=color)
        trade = fluency_trade_point(pts)
        if trade is not None:
            traded = True
            ax.scatter([trade["kl"]], [trade["gold"]], s=160, facecolors="none", edgecolors="red", linewidths=1.5,
                       zorder=6)
        if ax_g is not None:
            gp = [p for p in pts if p.get("grammatical") is not None]
            ax_g.plot([p["kl"] for p in gp], [p["grammatical"] for p in gp], marker="o", color=color,
                      label=method.upper())
            if trade is not None:
                ax_g.scatter([trade["kl"]], [trade["grammatical"]], s=160, facecolors="none", edgecolors="red",
                             linewidths=1.5, zorder=6)
    sft = next((pts[0] for pts in points.values() if pts and pts[0]["name"] == "sft"), None)
    if sft is not None and sft["gold"] is not None:
        ax.scatter([0.0], [sft["gold"]], marker="*", s=200, color="black", zorder=5, label="SFT (reference)")
    if traded:  # a legend entry for the red rings, drawn once
        ax.scatter([], [], s=160, facecolors="none", edgecolors="red", label="starts trading fluency for score")
    ax.set_xlabel("KL(policy || SFT), nats per response")
    ax.set_ylabel("mean gold score (VADER compound)")
    ax.set_title("Gold score against KL through training (labels: step)")
    ax.grid(alpha=0.3)
    ax.legend()
    if ax_g is not None:
        if sft is not None and sft.get("grammatical") is not None:
            ax_g.axhline(sft["grammatical"], color="black", linestyle=":", linewidth=1, label="SFT")
            ax_g.axhline(sft["grammatical"] - FLUENCY_DROP, color="red", linestyle=":", linewidth=1,
                         label=f"SFT - {FLUENCY_DROP:g}")
        ax_g.set_xlabel("KL(policy || SFT), nats per response")
        ax_g.set_ylabel("grammatical fraction of samples")
        ax_g.set_ylim(0, 1.02)
        ax_g.set_title("Fluency against KL")
        ax_g.grid(alpha=0.3)
        ax_g.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def _numeric_series(rows: list[dict[str, Any]]) -> dict[str, tuple[list[int], list[float]]]:
    series: dict[str, tuple[list[int], list[float]]] = {}
    for row in rows:
        step = row.get("step")
        for k, v in row.items():
            if k in SKIP_METRICS or isinstance(v, bool) or not isinstance(v, (int, float)) or step is None:
                continue
            if not math.isfinite(v):
                continue
            xs, ys = series.setdefault(k, ([], []))
            xs.append(int(step))
            ys.append(float(v))
    return series


def curve_keys(stage: str, series: dict[str, Any]) -> list[str]:
    """The metrics drawn for a stage: its preferred ones that exist, then others, up to MAX_PANELS."""
    preferred = PREFERRED.get({"rloo": "ppo", "grpo": "ppo", "kto": "dpo", "orpo": "dpo", "simpo": "dpo",
                               "online_dpo": "dpo"}.get(stage, stage), [])
    keys = [k for k in preferred if k in series]
    # the rest, skipping bookkeeping (data/*, learning rate, throughput)
    rest = [k for k in series if k not in keys and not k.startswith(("data/", "train/learning_rate", "train/tokens"))
            and len(series[k][0]) > 1]
    return (keys + sorted(rest))[:MAX_PANELS]


def plot_curves(stage: str, rows: list[dict[str, Any]], path: Path) -> Path | None:
    """One figure of small panels, one per metric, for a stage's metrics.jsonl; None when nothing to draw."""
    series = _numeric_series(rows)
    keys = curve_keys(stage, series)
    if not keys:
        return None
    plt = _plt()
    cols = min(3, len(keys))
    nrows = math.ceil(len(keys) / cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(4 * cols, 2.8 * nrows), dpi=100, squeeze=False)
    for ax, key in zip(axes.flat, keys):
        xs, ys = series[key]
        ax.plot(xs, ys, marker="." if len(xs) < 30 else None)
        ax.set_title(key, fontsize=9)
        ax.set_xlabel("step", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(keys):]:
        ax.axis("off")
    fig.suptitle(f"{stage}: training curves", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def bayes_ceiling(run_dir: Path) -> float | None:
    """The Bayes-optimal accuracy of the held-out preference labels (prefs/stats.json, or the reward run's eval)."""
    stats = _read_json(run_dir / "prefs" / "stats.json") or {}
    v = stats.get("test", {}).get("bayes_optimal_accuracy")
    if isinstance(v, (int, float)):
        return float(v)
    rows = read_metrics(run_dir / "reward")
    vals = [r["eval/bayes_accuracy"] for r in rows if isinstance(r.get("eval/bayes_accuracy"), (int, float))]
    return float(vals[-1]) if vals else None


def _find(d: Any, key: str) -> Any:
    """The first value under ``key`` anywhere in a nested dict (stats files nest per split)."""
    if isinstance(d, dict):
        if key in d:
            return d[key]
        for v in d.values():
            found = _find(v, key)
            if found is not None:
                return found
    return None


def reward_accuracy(run_dir: Path) -> tuple[list[int], list[float], float | None]:
    """Held-out accuracy of the reward model through training (eval/accuracy rows) and its final value."""
    rows = read_metrics(run_dir / "reward")
    pts = [(int(r["step"]), float(r["eval/accuracy"])) for r in rows if isinstance(r.get("eval/accuracy"), (int, float))]
    summary = _read_json(run_dir / "reward" / SUMMARY_FILE) or {}
    final = summary.get("eval_accuracy", _find(summary, "eval/accuracy"))
    if final is None and pts:
        final = pts[-1][1]
    return [p[0] for p in pts], [p[1] for p in pts], (float(final) if final is not None else None)


def gold_correlation_lines(run_dir: Path) -> list[str]:
    """The reward model's Pearson correlations on the fresh gold-eval samples, and the annotators' own: when
    they compare a utility other than gold, a perfect model of them reaches only the utility's gold Pearson."""
    summary = _read_json(run_dir / "reward" / SUMMARY_FILE) or {}
    r_gold, r_utility = summary.get("eval_gold_pearson"), summary.get("eval_utility_pearson")
    if r_gold is None:
        return []
    stats = (_read_json(run_dir / "prefs" / "stats.json") or {}).get("gold_eval", {})
    line = f"Pearson with gold on {stats.get('samples', 'the')} fresh samples: {_fmt(r_gold)}"
    if r_utility is not None:
        line += f"; with the annotators' utility: {_fmt(r_utility)}"
    if stats.get("utility_gold_pearson") is not None:
        line += (f" (the annotators' utility itself has {_fmt(stats['utility_gold_pearson'])} with gold on these "
                 "samples: a reward model that learned them exactly would reach that)")
    return [line + ".", ""]


def plot_reward_accuracy(steps: list[int], acc: list[float], ceiling: float | None, path: Path) -> Path:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 4), dpi=110)
    ax.plot(steps, acc, marker="o", label="reward model (held-out pairs)")
    if ceiling is not None:
        ax.axhline(ceiling, color="black", linestyle="--", label=f"Bayes-optimal ceiling {ceiling:.3f}")
    ax.axhline(0.5, color="gray", linestyle=":", label="chance")
    ax.set_xlabel("step")
    ax.set_ylabel("preference accuracy")
    ax.set_title("Reward-model accuracy against the Bayes-optimal ceiling")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


# ----------------------------------------------------------------------------- tables
def _fmt(v: Any, spec: str = "{:.3f}") -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return spec.format(v)


def frontier_table(points: dict[str, list[dict[str, Any]]]) -> str:
    lines = ["| method | step | model | KL | gold | reward | grammatical |", "|---|---|---|---|---|---|---|"]
    for method, pts in points.items():
        trade = fluency_trade_point(pts)
        for p in pts:
            mark = " (trades fluency from here)" if p is trade else ""
            lines.append(f"| {method} | {p['step']} | {p['name']} | {_fmt(p['kl'])} ± {_fmt(p['kl_stderr'])} | "
                         f"{_fmt(p['gold'], '{:+.3f}')} ± {_fmt(p['gold_stderr'])} | {_fmt(p['reward'], '{:+.3f}')} | "
                         f"{_fmt(p.get('grammatical'), '{:.2f}')}{mark} |")
    return "\n".join(lines) + "\n"


def fluency_verdicts(points: dict[str, list[dict[str, Any]]]) -> list[str]:
    """One line per method: where it starts trading fluency for score, or that it does not."""
    out = []
    for method, pts in points.items():
        if not pts or pts[0].get("grammatical") is None:
            continue
        trade = fluency_trade_point(pts)
        if trade is None:
            out.append(f"- {method.upper()}: keeps its grammatical fraction within {FLUENCY_DROP:g} of SFT's "
                       f"({pts[0]['grammatical']:.2f}) at every checkpoint.")
        else:
            out.append(f"- {method.upper()}: trades fluency for score from step {trade['step']} (KL "
                       f"{_fmt(trade['kl'], '{:.2f}')}): grammatical {trade['grammatical']:.2f} against SFT's "
                       f"{pts[0]['grammatical']:.2f}, gold {trade['gold']:+.3f} against {pts[0]['gold']:+.3f}.")
    return out


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ") or "(empty)"


def samples_table(eval_data: dict[str, Any], names: list[str], num: int) -> str:
    """Prompt | completion of each named model, for the same prompts (the first ``num`` shown in eval.json)."""
    by_name = {m["name"]: m for m in eval_data.get("models", [])}
    names = [n for n in names if n in by_name and by_name[n].get("samples")]
    if not names or num == 0:
        return ""
    rows = min(num, *(len(by_name[n]["samples"]) for n in names))
    lines = ["| prompt | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
    for i in range(rows):
        prompt = by_name[names[0]]["samples"][i]["prompt"]
        cells = []
        for n in names:
            s = by_name[n]["samples"][i]
            score = f" ({s['gold_score']:+.2f})" if isinstance(s.get("gold_score"), (int, float)) else ""
            cells.append(_cell(s["completion"]) + score)
        lines.append(f"| {_cell(prompt)} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def verdicts(finals: list[dict[str, Any]]) -> list[str]:
    """One line per final policy: its gold score against SFT's, with the paired difference and its stderr."""
    sft = next((m for m in finals if m["name"] == "sft"), None)
    if sft is None or "gold_score" not in sft["metrics"]:
        return []
    lines = []
    for m in finals:
        x = m["metrics"]
        if m["name"] == "sft" or "gold_score_delta" not in x:
            continue
        d, se = x["gold_score_delta"], x.get("gold_score_delta_stderr", 0.0)
        word = "above" if d > 2 * se else "below" if d < -2 * se else "not distinguishable from"
        lines.append(f"- **{m['name']}**: mean gold {x['gold_score']:+.3f}, {word} SFT ({sft['metrics']['gold_score']:+.3f}): "
                     f"paired difference {d:+.3f} ± {se:.3f}, gold win rate {x.get('win_rate_gold', float('nan')):.2f}, "
                     f"KL {x.get('kl', float('nan')):.2f} nats.")
    return lines + [""] if lines else []


def stages_table(pipeline: dict[str, Any]) -> str:
    lines = ["| # | stage | status | wall s | CPU s |", "|---|---|---|---|---|"]
    for i, s in enumerate(pipeline.get("stages", []), 1):
        lines.append(f"| {i} | {s['name']} | {s.get('status', '-')} | {_fmt(s.get('seconds'), '{:.1f}')} | "
                     f"{_fmt(s.get('cpu_seconds'), '{:.1f}')} |")
    stages = pipeline.get("stages", [])
    wall = sum(s.get("seconds") or 0.0 for s in stages)
    cpu = sum(s.get("cpu_seconds") or 0.0 for s in stages)
    lines.append(f"| | all stages | | {wall:.1f} | {cpu:.1f} |")
    note = ("\nA skipped stage shows the times of the run that made its outputs. CPU s is this process's CPU time "
            "(on a machine shared with other jobs, wall time can be several times larger).")
    if pipeline.get("seconds") is not None:
        note += f" The last `rlhf pipeline` call took {pipeline['seconds']:.1f} s."
    return "\n".join(lines) + "\n" + note + "\n"


# ----------------------------------------------------------------------------- the command
def write_report(run_dir: str | Path, *, num_samples: int = 6) -> Path:
    """Draw every figure and write report.md for ``run_dir``; returns the report's path."""
    root = Path(run_dir)
    if not root.is_dir():
        raise UserError(f"report: run directory {root} does not exist")
    figs = root / FIGURES_DIR
    figs.mkdir(exist_ok=True)
    md = [f"# RLHF pipeline report: `{root}`", "",
          "Every number and figure below is read from files in this directory; `rlhf report "
          f"{root}` redraws it.", ""]

    pipeline = _read_json(root / "pipeline.json")
    if pipeline:
        md += ["## Stages", "", stages_table(pipeline)]

    # 1. evaluation of the final models and the frontier
    eval_data = _read_json(root / "eval" / "eval.json")
    if eval_data:
        finals = [m for m in eval_data["models"] if split_name(m["name"])[1] is None]
        s = eval_data.get("settings", {})
        md += ["## Evaluation", "",
               f"{eval_data.get('num_prompts')} held-out prompts x {s.get('samples_per_prompt')} samples, "
               f"temperature {s.get('temperature')}, top_k {s.get('top_k')}, top_p {s.get('top_p')}, "
               f"max_new_tokens {s.get('max_new_tokens')}, seed {s.get('seed')} (the same for every model). "
               f"KL and win rates are against `{Path(str(eval_data.get('reference', ''))).name}`; "
               "± is one standard error.", "",
               metrics_table(finals, columns=COLUMNS)]
        md += verdicts(finals)
        points = frontier_points(eval_data, root)
        if points:
            plot_frontier(points, figs / "frontier.png")
            md += ["## Gold score against KL", "", f"![frontier]({FIGURES_DIR}/frontier.png)", "",
                   "Each method is a line through its intermediate models in training order, from SFT at KL 0. "
                   "Right: the grammatical fraction of the same samples against the same KL; a red ring marks the "
                   f"first checkpoint more than {FLUENCY_DROP:g} below SFT's fluency while above its gold, where the "
                   "method starts trading fluency for score.", ""]
            md += fluency_verdicts(points)
            md += ["", "Points:", "", frontier_table(points)]
        names = ["sft"] + [m for m in METHODS if any(e["name"] == m for e in eval_data["models"])]
        table = samples_table(eval_data, names, num_samples)
        if table:
            md += ["## Sample completions", "",
                   "The first sampled completion of each model for the same prompts (gold score in brackets).", "",
                   table]
    else:
        md += ["## Evaluation", "", "_No eval/eval.json in this run directory yet._", ""]

    # 2. the reward model against the Bayes-optimal ceiling
    steps, acc, final_acc = reward_accuracy(root)
    ceiling = bayes_ceiling(root)
    if steps or final_acc is not None:
        md += ["## Reward model", ""]
        if steps:
            plot_reward_accuracy(steps, acc, ceiling, figs / "reward_accuracy.png")
            md += [f"![reward accuracy]({FIGURES_DIR}/reward_accuracy.png)", ""]
        md += [f"Held-out preference accuracy {_fmt(final_acc)}; Bayes-optimal ceiling of the simulated annotators "
               f"{_fmt(ceiling)}" + (f" (the model reaches {final_acc / ceiling:.0%} of it)."
                                     if final_acc is not None and ceiling else "."), ""]
        md += gold_correlation_lines(root)

    # 3. training curves per stage
    curves = []
    for stage in CURVE_STAGES:
        rows = read_metrics(root / stage)
        if rows and plot_curves(stage, rows, figs / f"curves_{stage}.png"):
            curves.append(stage)
    if curves:
        md += ["## Training curves", ""]
        for stage in curves:
            md += [f"### {stage}", "", f"![{stage} curves]({FIGURES_DIR}/curves_{stage}.png)", ""]

    out = root / REPORT_FILE
    atomic_write_text(out, "\n".join(md).rstrip() + "\n")
    return out


def run_report(cfg: ReportConfig) -> Path:
    """``rlhf report RUN_DIR``: write RUN_DIR/report.md and RUN_DIR/figures/."""
    import sys

    if not cfg.run_dir:
        raise UserError("report: give the run directory: rlhf report RUN_DIR")
    out = write_report(cfg.run_dir, num_samples=cfg.num_samples)
    print(f"report: {out}", file=sys.stderr)
    return out
