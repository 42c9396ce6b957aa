"""Evaluate model directories on one prompt set: gold score, reward score, KL to a reference, win rates, diversity.

Every model is sampled with the SAME settings and the SAME seed (the project's one sampler,
:func:`rlhf.sampling.sample_responses`), and every number is computed from those samples:

===================  ==========================================================================================
``gold_score``       mean gold-judge score of the responses (where the task has a gold judge), with its stderr
``reward_score``     mean reward-model score (when ``reward_model`` is given), with its stderr
``kl``               sequence KL(policy || reference), Monte-Carlo: y ~ policy, ``KL ~ mean_y sum_t
                     [log pi(y_t | x, y_<t) - log ref(y_t | x, y_<t)]`` over the response tokens (EOS included),
                     the log-probs from :func:`rlhf.sequence.sequence_logprobs` (the one shift and mask).
                     With ``temperature=1, top_k=0, top_p=1`` the samples come from pi itself and the estimate is
                     unbiased for the KL of the response distributions cut at ``max_new_tokens`` tokens
``*_score_delta``    mean paired difference to the reference's response for the same prompt and sample index,
                     with its (paired) stderr: the statistic that says whether a model beats the reference
``win_rate_gold``    P(judge(policy response) > judge(reference response)) for the same prompt and sample index,
                     ties counted 1/2; the reference's own samples come from the same sampler and seed
``win_rate_reward``  the same with the reward model as the judge
``distinct_1/2``     distinct n-grams / all n-grams over every response (whitespace words; Li et al. 2016)
``mean_length``      response tokens per response (EOS included)
``eos_rate``         fraction of responses that ended with EOS within ``max_new_tokens``
``grammatical``      fraction of (prompt, response) pairs the task's grammar recognises
===================  ==========================================================================================

Outputs in ``output_dir``: ``eval.json`` (settings, the reference, one entry per model with its metrics and a few
sample completions), ``eval.md`` (the table, also printed), ``samples/<name>.jsonl`` (every prompt/response with
its scores), ``models/<name>.json`` (one model's result; ``--resume`` reuses those whose settings match).

Reusable pieces: :func:`evaluate_models` here; the statistics and the table (:func:`~rlhf.evaluation.distinct_n`,
:func:`~rlhf.evaluation.win_rate`, :func:`~rlhf.evaluation.mean_stderr`, :func:`~rlhf.evaluation.metrics_table`)
are :mod:`rlhf.evaluation`'s, sampling and KL :mod:`rlhf.sampling`'s.
"""

from __future__ import annotations

import json
import statistics
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rl_core.infra.config import UserError, check, check_positive, option
from rl_core.infra.runs import atomic_write_text, write_json
from rlhf.evaluation import COLUMNS, EVAL_FILE, distinct_n, mean_stderr, metrics_table, read_eval, win_rate  # noqa: F401
from rlhf.models import FrozenDtype, frozen_dtype, load_causal_lm, load_tokenizer
from rlhf.sampling import SamplingConfig, Samples, load_prompts, sample_responses, sequence_kl
from rlhf.scorers import call_scorer, load_function, load_scorer

TABLE_FILE = "eval.md"



@dataclass
class EvaluateConfig(SamplingConfig):
    """``rlhf evaluate``: sample every model with one sampling section and seed, and measure the samples."""

    output_dir: str = option("runs/eval", "directory for eval.json, eval.md and the samples")
    models: list[str] = option([], "model directories to evaluate")
    names: list[str] = option([], "a display name per model (default: each directory's name)")
    reference: str = option("", "reference model directory for KL and win rates (default: the first model)")
    ref_dtype: FrozenDtype = option("fp32", "dtype of the reference (it is also sampled, as itself) and the reward "
                                    "model: bf16/fp16 halve their memory; KL and scores are less exact (bf16 keeps "
                                    "~3 significant digits)")
    prompts: str = option("", "prompt file (jsonl/json/csv/parquet/save_to_disk) with a 'prompt' field")
    max_prompts: int = option(200, "evaluate on the first N prompts (0 = all)")
    samples_per_prompt: int = option(1, "responses sampled per prompt (more = tighter KL and score estimates)")
    max_prompt_length: int = option(64, "prompts longer than this keep their last tokens")
    batch_size: int = option(64, "prompts per sampling / scoring batch")
    seed: int = option(0, "sampling seed (the same for every model)")
    gold_judge: str | None = option(None, "gold judge 'module:function' (prompts, responses) -> scores, e.g. "
                                    "rlhf.tasks.sentiment:gold_judge (the sentiment task's); null = none")
    reward_model: str | None = option(None, "reward-model directory to score responses with; null = none")
    grammar: str | None = option(None, "'module:function' (prompts, responses) -> fraction grammatical, e.g. "
                                 "rlhf.tasks.sentiment:grammatical_fraction; null = none")
    num_shown: int = option(8, "sample completions per model kept in eval.json (for the report)")

    def __post_init__(self) -> None:
        super().__post_init__()
        check_positive(self, "samples_per_prompt", "max_prompt_length", "batch_size")
        check_positive(self, "max_prompts", "num_shown", allow_zero=True)
        check(not self.names or len(self.names) == len(self.models),
              f"names: {len(self.names)} names for {len(self.models)} models")
        check(len(set(self.names)) == len(self.names), f"names must be unique, got {self.names}")

    def settings(self) -> dict[str, Any]:
        """Everything a model's result depends on besides the model itself (resume compares these)."""
        keys = ("prompts", "max_prompts", "samples_per_prompt", "max_new_tokens", "max_prompt_length", "temperature",
                "top_k", "top_p", "seed", "gold_judge", "reward_model", "grammar", "num_shown", "ref_dtype")
        return {k: getattr(self, k) for k in keys} | {"reference": self.reference_dir}

    @property
    def reference_dir(self) -> str:
        return self.reference or (self.models[0] if self.models else "")

    @property
    def model_names(self) -> list[str]:
        return list(self.names) if self.names else [Path(m).name for m in self.models]


def judges_line(cfg: EvaluateConfig) -> str:
    """The judges an evaluation uses, named as the config gives them (``none`` when there are none)."""
    named = [f"gold {cfg.gold_judge}" if cfg.gold_judge else "", f"reward {cfg.reward_model}" if cfg.reward_model else "",
             f"grammar {cfg.grammar}" if cfg.grammar else ""]
    return ", ".join(n for n in named if n) or "none (give gold_judge, reward_model or grammar to score responses)"


# ----------------------------------------------------------------------------- one model
def _model_metrics(samples: Samples, scores: dict[str, list[float]], ref_scores: dict[str, list[float]],
                   kl: list[float] | None, grammar: Any) -> dict[str, float]:
    m: dict[str, float] = {"n": len(samples.responses)}
    for key in ("gold", "reward"):
        if key in scores:
            m[f"{key}_score"], m[f"{key}_score_stderr"] = mean_stderr(scores[key])
            # paired with the reference's response to the same prompt and sample index: the difference's
            # stderr is what says whether a model beats the reference
            m[f"{key}_score_delta"], m[f"{key}_score_delta_stderr"] = mean_stderr(
                [a - b for a, b in zip(scores[key], ref_scores[key])])
            m[f"win_rate_{key}"] = win_rate(scores[key], ref_scores[key])
    if kl is not None:
        m["kl"], m["kl_stderr"] = mean_stderr(kl)
    m["distinct_1"] = distinct_n(samples.responses, 1)
    m["distinct_2"] = distinct_n(samples.responses, 2)
    m["mean_length"] = statistics.fmean(samples.lengths) if samples.lengths else 0.0
    m["eos_rate"] = statistics.fmean(samples.ended) if samples.ended else 0.0
    if grammar is not None:
        m["grammatical"] = float(grammar(samples.prompts, samples.responses))
    return m


def evaluate_models(models: Sequence[str], names: Sequence[str], reference: str, prompts: Sequence[str], *,
                    cfg: EvaluateConfig, cached: dict[str, dict[str, Any]] | None = None,
                    on_result: Any = None) -> list[dict[str, Any]]:
    """Sample, score and measure each model against ``reference``; returns one result dict per model.

    ``cached`` maps a name to an earlier result to reuse (its samples are not redrawn); ``on_result(result,
    rows)`` is called after each newly evaluated model with its per-response rows (for writing them out).
    """
    cached = cached or {}
    if all(name in cached for name in names):
        return [cached[name] for name in names]
    prompt_list = [p for p in prompts for _ in range(cfg.samples_per_prompt)]
    scorers: dict[str, Any] = {}
    if cfg.gold_judge:
        scorers["gold"] = load_scorer(cfg.gold_judge, batch_size=cfg.batch_size)
    if cfg.reward_model:
        scorers["reward"] = load_scorer(cfg.reward_model, batch_size=cfg.batch_size, dtype=cfg.ref_dtype)
    grammar = load_function(cfg.grammar, "grammar") if cfg.grammar else None
    # say which judges score the responses: none is a task default, so a user's data gets only what it names
    print("evaluate: judges: " + judges_line(cfg), file=sys.stderr, flush=True)
    sampling = dict(**cfg.sampling_kwargs(), batch_size=cfg.batch_size, seed=cfg.seed,
                    max_prompt_length=cfg.max_prompt_length)

    def score_all(samples: Samples) -> dict[str, list[float]]:
        return {k: call_scorer(s, samples.prompts, samples.responses, f"{k} scorer") for k, s in scorers.items()}

    # 1. the reference: its samples are the opponents of every win rate
    tokenizer = load_tokenizer(reference, padding_side="left")
    ref_model = load_causal_lm(reference, tokenizer, dtype=frozen_dtype(cfg.ref_dtype))
    ref_model.eval()
    ref_samples = sample_responses(ref_model, tokenizer, prompt_list, **sampling)
    ref_scores = score_all(ref_samples)

    results = []
    for path, name in zip(models, names):
        if name in cached:
            results.append(cached[name])
            continue
        t0 = time.perf_counter()
        same_as_ref = Path(path).resolve() == Path(reference).resolve()
        # 2. sample (the reference's samples are already drawn with the same seed and settings)
        if same_as_ref:
            model, samples, scores = ref_model, ref_samples, ref_scores
        else:
            model_tok = load_tokenizer(path, padding_side="left")
            if model_tok.get_vocab() != tokenizer.get_vocab():
                raise UserError(f"evaluate: {path} has a different tokenizer from the reference {reference}; "
                                "KL and win rates need one vocabulary")
            model = load_causal_lm(path, tokenizer)
            model.eval()
            samples = sample_responses(model, tokenizer, prompt_list, **sampling)
            # 3. score with the gold judge and the reward model
            scores = score_all(samples)
        # 4. KL(policy || reference) from the policy's own samples (exactly 0 for the reference itself). With
        #    exact sampling the sampler's log-probs are the policy's, so only the reference runs a forward pass;
        #    otherwise both are re-scored at temperature 1 (the models' own distributions).
        policy_for_kl = None if cfg.exact_sampling else model
        kl = [0.0] * len(samples.responses) if same_as_ref else \
            [float(v) for r in samples.rollouts for v in sequence_kl(policy_for_kl, ref_model, r).tolist()]
        metrics = _model_metrics(samples, scores, ref_scores, kl, grammar)
        rows = [{"prompt": p, "completion": c, **{f"{key}_score": s[i] for key, s in scores.items()},
                 "kl": k, "length": n, "eos": e}
                for i, (p, c, n, e, k) in enumerate(zip(samples.prompts, samples.responses, samples.lengths,
                                                        samples.ended, kl))]
        # the first sample of each of the first num_shown prompts: the same prompts for every model
        shown = rows[::cfg.samples_per_prompt][:cfg.num_shown]
        result = {"name": name, "path": str(path), "metrics": metrics, "samples": shown,
                  "seconds": round(time.perf_counter() - t0, 2)}
        if on_result is not None:
            on_result(result, rows)
        results.append(result)
        print(f"evaluate: {name}: " + ", ".join(f"{k} {metrics[k]:.3f}" for k, _, _ in COLUMNS if k in metrics)
              + f" ({result['seconds']:.1f}s)", file=sys.stderr, flush=True)
    return results


# ----------------------------------------------------------------------------- the command
def run_evaluate(cfg: EvaluateConfig, resume: bool = False) -> dict[str, Any]:
    """Evaluate ``cfg.models`` against ``cfg.reference`` and write eval.json / eval.md / samples (see module doc)."""
    if not cfg.models:
        raise UserError("evaluate: models: give at least one model directory")
    names = cfg.model_names
    if len(set(names)) != len(names):
        raise UserError(f"evaluate: model directory names repeat ({names}); give names: one per model")
    if not cfg.exact_sampling:
        print("evaluate: warning: temperature/top_k/top_p change the sampling distribution, so 'kl' is not an "
              "unbiased estimate of KL(policy || reference)", file=sys.stderr)
    out = Path(cfg.output_dir)
    per_model = out / "models"
    settings = cfg.settings()

    # 1. results of an interrupted run with the same settings are reused (--resume)
    cached: dict[str, dict[str, Any]] = {}
    if resume and per_model.is_dir():
        for name, path in zip(names, cfg.models):
            f = per_model / f"{_safe(name)}.json"
            if f.is_file():
                saved = json.loads(f.read_text())
                if saved.get("settings") == settings and saved.get("path") == str(path):
                    cached[name] = saved["result"]

    def save_one(result: dict[str, Any], rows: list[dict[str, Any]]) -> None:
        atomic_write_text(out / "samples" / f"{_safe(result['name'])}.jsonl",
                          "".join(json.dumps(r) + "\n" for r in rows))
        write_json(per_model / f"{_safe(result['name'])}.json",
                   {"settings": settings, "path": result["path"], "result": result})

    # 2. sample, score and measure every model (prompts rendered as the reference's tokenizer renders chat)
    prompts = load_prompts(cfg.prompts, load_tokenizer(cfg.reference_dir, padding_side="left"),
                           max_prompts=cfg.max_prompts, what="evaluate: prompts")
    t0 = time.perf_counter()
    results = evaluate_models(cfg.models, names, cfg.reference_dir, prompts, cfg=cfg, cached=cached,
                              on_result=save_one)

    # 3. eval.json and the table
    table = metrics_table(results)
    report = {"settings": settings, "reference": cfg.reference_dir, "num_prompts": len(prompts),
              "exact_kl": cfg.exact_sampling, "models": results, "runtime_s": round(time.perf_counter() - t0, 2)}
    write_json(out / EVAL_FILE, report)
    atomic_write_text(out / TABLE_FILE, table)
    print(table, flush=True)
    return report


def _safe(name: str) -> str:
    """A file name for a model name (``ppo@20`` stays readable; path separators do not)."""
    return "".join(c if c.isalnum() or c in "-_.@" else "_" for c in name)
