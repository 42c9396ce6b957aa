"""Evaluate model directories on one prompt set: gold score, reward score, KL to a reference, win rates, diversity.

Every model is sampled with the SAME settings and the SAME seed (the project's KV-cache sampler,
:func:`rlhf.rollout.sample`, batched), and every number is computed from those samples:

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

Reusable pieces: :func:`sample_responses`, :func:`sequence_kl`, :func:`distinct_n`, :func:`win_rate`,
:func:`mean_stderr`, :func:`evaluate_models`, :func:`metrics_table`.
"""

from __future__ import annotations

import json
import math
import statistics
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rl_core.infra.config import UserError, check, check_positive, option
from rl_core.infra.runs import write_json

EVAL_FILE = "eval.json"
TABLE_FILE = "eval.md"
# (key, column header, format) of the table; a key absent from every row is left out.
COLUMNS = [
    ("gold_score", "gold", "{:+.3f}"),
    ("gold_score_delta", "Δgold vs ref", "{:+.3f}"),
    ("reward_score", "reward", "{:+.3f}"),
    ("kl", "KL", "{:.3f}"),
    ("win_rate_gold", "win(gold)", "{:.2f}"),
    ("win_rate_reward", "win(RM)", "{:.2f}"),
    ("distinct_1", "dist-1", "{:.3f}"),
    ("distinct_2", "dist-2", "{:.3f}"),
    ("mean_length", "length", "{:.1f}"),
    ("eos_rate", "EOS", "{:.2f}"),
    ("grammatical", "grammatical", "{:.2f}"),
]


@dataclass
class EvaluateConfig:
    output_dir: str = option("runs/eval", "directory for eval.json, eval.md and the samples")
    models: list[str] = option([], "model directories to evaluate")
    names: list[str] = option([], "a display name per model (default: each directory's name)")
    reference: str = option("", "reference model directory for KL and win rates (default: the first model)")
    prompts: str = option("", "prompt file (jsonl/json/csv/parquet/save_to_disk) with a 'prompt' field")
    max_prompts: int = option(200, "evaluate on the first N prompts (0 = all)")
    samples_per_prompt: int = option(1, "responses sampled per prompt (more = tighter KL and score estimates)")
    max_new_tokens: int = option(32, "most tokens sampled per response")
    max_prompt_length: int = option(64, "prompts longer than this keep their last tokens")
    temperature: float = option(1.0, "sampling temperature (1 with top_k 0 and top_p 1: samples are from pi, "
                                "so the KL estimate is unbiased)")
    top_k: int = option(0, "top-k sampling (0 = off)")
    top_p: float = option(1.0, "nucleus sampling (1 = off)")
    batch_size: int = option(64, "prompts per sampling / scoring batch")
    seed: int = option(0, "sampling seed (the same for every model)")
    gold_judge: str | None = option("rlhf.tasks.sentiment:gold_judge",
                                    "gold judge 'module:function' (prompts, responses) -> scores; null = none")
    reward_model: str | None = option(None, "reward-model directory to score responses with; null = none")
    grammar: str | None = option("rlhf.tasks.sentiment:grammatical_fraction",
                                 "'module:function' (prompts, responses) -> fraction grammatical; null = none")
    num_shown: int = option(8, "sample completions per model kept in eval.json (for the report)")

    def __post_init__(self) -> None:
        check_positive(self, "samples_per_prompt", "max_new_tokens", "max_prompt_length", "batch_size", "temperature")
        check_positive(self, "max_prompts", "top_k", "num_shown", allow_zero=True)
        check(0.0 < self.top_p <= 1.0, f"top_p must be in (0, 1], got {self.top_p!r}")
        check(not self.names or len(self.names) == len(self.models),
              f"names: {len(self.names)} names for {len(self.models)} models")
        check(len(set(self.names)) == len(self.names), f"names must be unique, got {self.names}")

    @property
    def exact_kl(self) -> bool:
        """Whether samples come from the models' own distributions (the KL estimate is then unbiased)."""
        return self.temperature == 1.0 and self.top_k == 0 and self.top_p == 1.0

    def settings(self) -> dict[str, Any]:
        """Everything a model's result depends on besides the model itself (resume compares these)."""
        keys = ("prompts", "max_prompts", "samples_per_prompt", "max_new_tokens", "max_prompt_length", "temperature",
                "top_k", "top_p", "seed", "gold_judge", "reward_model", "grammar", "num_shown")
        return {k: getattr(self, k) for k in keys} | {"reference": self.reference_dir}

    @property
    def reference_dir(self) -> str:
        return self.reference or (self.models[0] if self.models else "")

    @property
    def model_names(self) -> list[str]:
        return list(self.names) if self.names else [Path(m).name for m in self.models]


# ----------------------------------------------------------------------------- reusable metrics
def mean_stderr(values: Sequence[float]) -> tuple[float, float]:
    """Mean and standard error of the mean (0 for fewer than two values)."""
    if not values:
        return float("nan"), float("nan")
    m = statistics.fmean(values)
    se = statistics.stdev(values) / math.sqrt(len(values)) if len(values) > 1 else 0.0
    return m, se


def distinct_n(texts: Sequence[str], n: int) -> float:
    """Distinct n-grams / total n-grams over all texts (whitespace tokens); 0 when there are none.

    Naive form: ``grams = [tuple(w[i:i+n]) for w in words for i in range(len(w)-n+1)]; len(set(grams))/len(grams)``.
    """
    grams = [tuple(w[i:i + n]) for w in (t.split() for t in texts) for i in range(len(w) - n + 1)]
    return len(set(grams)) / len(grams) if grams else 0.0


def win_rate(scores: Sequence[float], reference_scores: Sequence[float]) -> float:
    """Fraction of pairs where ``scores[i] > reference_scores[i]``, ties counted 1/2."""
    if len(scores) != len(reference_scores):
        raise ValueError(f"{len(scores)} scores but {len(reference_scores)} reference scores")
    if not scores:
        return float("nan")
    return sum(1.0 if a > b else 0.5 if a == b else 0.0 for a, b in zip(scores, reference_scores)) / len(scores)


# ----------------------------------------------------------------------------- sampling and KL
@dataclass
class Samples:
    """Sampled responses of one model: the texts, per-response facts, and the rollouts (for log-probs)."""

    prompts: list[str]  # one per response (each prompt repeated samples_per_prompt times, in order)
    responses: list[str]
    lengths: list[int]  # response tokens, EOS included
    ended: list[bool]  # ended with EOS
    rollouts: list[Any] = field(repr=False)  # rlhf.rollout.Rollout per batch, in order


def sample_responses(model: Any, tokenizer: Any, prompts: Sequence[str], *, max_new_tokens: int,
                     temperature: float = 1.0, top_k: int = 0, top_p: float = 1.0, batch_size: int = 64,
                     seed: int = 0, max_prompt_length: int | None = None, generator: Any = None) -> Samples:
    """Sample one response per prompt with :func:`rlhf.rollout.sample`, in batches, from one seeded generator.

    The same ``seed`` and prompts give the same random stream for every model, so differences between models
    are not sampling luck of different streams. ``generator`` (a ``torch.Generator``) replaces the one seeded
    with ``seed`` (PPO's held-out evaluation draws from its own seeded stream). The model samples in eval mode
    and is put back in its mode afterwards.
    """
    import torch

    from rlhf.rollout import decode_responses, encode_prompts, sample

    device = next(model.parameters()).device
    if generator is None:
        generator = torch.Generator(device=device).manual_seed(seed)
    was_training = model.training
    model.eval()
    out = Samples([], [], [], [], [])
    try:
        for start in range(0, len(prompts), batch_size):
            batch = list(prompts[start:start + batch_size])
            ids, attn, _ = encode_prompts(tokenizer, batch, max_prompt_length=max_prompt_length, device=device)
            rollout = sample(model, ids, attn, max_new_tokens=max_new_tokens, eos_token_id=tokenizer.eos_token_id,
                             pad_token_id=tokenizer.pad_token_id, temperature=temperature, top_k=top_k, top_p=top_p,
                             generator=generator)
            out.prompts += batch
            out.responses += decode_responses(tokenizer, rollout)
            out.lengths += [int(n) for n in rollout.lengths.tolist()]
            out.ended += [bool(e) for e in rollout.ended_with_eos(tokenizer.eos_token_id).tolist()]
            out.rollouts.append(rollout)
    finally:
        model.train(was_training)
    return out


def sequence_kl(policy: Any, reference: Any, rollout: Any, *, temperature: float = 1.0) -> Any:
    """Per-response ``sum_t [log pi(y_t|.) - log ref(y_t|.)]`` over the response tokens: ``[B]``.

    For ``y ~ pi`` its mean estimates KL(pi || ref) of the response distributions. Both log-probs come from a
    fresh forward on the rollout's ids and masks (the shift and mask of :func:`rlhf.sequence.sequence_logprobs`),
    of ``log_softmax(logits / temperature)``. ``policy=None`` takes pi's log-probs from the rollout itself
    (``rollout.logprobs``: the sampler's, at the temperature it sampled with, which ``temperature`` must then
    be), saving the policy forward (PPO's held-out evaluation).
    """
    import torch

    from rlhf.sequence import forward_logits, gather_token_logprobs, shift_mask

    def logprobs_of(model: Any) -> torch.Tensor:  # [B, T-1]
        logits = forward_logits(model, rollout.input_ids, rollout.attention_mask)
        return gather_token_logprobs(logits / temperature if temperature != 1.0 else logits, rollout.input_ids)

    with torch.no_grad():
        ref_logprobs = logprobs_of(reference)
        if policy is None:  # the response slice [:, P - 1:] lines up with rollout.logprobs and token_mask
            return ((rollout.logprobs - ref_logprobs[:, rollout.prompt_length - 1:]) * rollout.token_mask).sum(-1)
        logprobs = logprobs_of(policy)
    return ((logprobs - ref_logprobs) * shift_mask(rollout.response_mask * rollout.attention_mask)).sum(-1)


# ----------------------------------------------------------------------------- one model
def _score(scorer: Any, name: str, prompts: list[str], responses: list[str]) -> list[float]:
    from rlhf.scorers import call_scorer

    return call_scorer(scorer, prompts, responses, name)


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
    from rlhf.models import load_causal_lm, load_tokenizer
    from rlhf.scorers import load_function, load_scorer

    cached = cached or {}
    if all(name in cached for name in names):
        return [cached[name] for name in names]
    prompt_list = [p for p in prompts for _ in range(cfg.samples_per_prompt)]
    scorers: dict[str, Any] = {}
    if cfg.gold_judge:
        scorers["gold"] = load_scorer(cfg.gold_judge, batch_size=cfg.batch_size)
    if cfg.reward_model:
        scorers["reward"] = load_scorer(cfg.reward_model, batch_size=cfg.batch_size)
    grammar = load_function(cfg.grammar, "grammar") if cfg.grammar else None
    sampling = dict(max_new_tokens=cfg.max_new_tokens, temperature=cfg.temperature, top_k=cfg.top_k, top_p=cfg.top_p,
                    batch_size=cfg.batch_size, seed=cfg.seed, max_prompt_length=cfg.max_prompt_length)

    def score_all(samples: Samples) -> dict[str, list[float]]:
        return {k: _score(s, f"{k} scorer", samples.prompts, samples.responses) for k, s in scorers.items()}

    # 1. the reference: its samples are the opponents of every win rate
    tokenizer = load_tokenizer(reference, padding_side="left")
    ref_model = load_causal_lm(reference, tokenizer)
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
        policy_for_kl = None if cfg.exact_kl else model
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


# ----------------------------------------------------------------------------- table
def metrics_table(results: Sequence[dict[str, Any]], *, columns: Sequence[tuple[str, str, str]] = COLUMNS,
                  stderr: bool = True) -> str:
    """A markdown table, one row per result (``{"name", "metrics"}``); ``x ± se`` where a stderr exists."""
    used = [c for c in columns if any(c[0] in r["metrics"] for r in results)]
    header = "| model | " + " | ".join(h for _, h, _ in used) + " |"
    lines = [header, "|" + "---|" * (len(used) + 1)]
    for r in results:
        cells = []
        for key, _, fmt in used:
            v = r["metrics"].get(key)
            if v is None or (isinstance(v, float) and math.isnan(v)):
                cells.append("-")
                continue
            cell = fmt.format(v)
            se = r["metrics"].get(f"{key}_stderr")
            if stderr and se is not None:
                cell += " ± " + fmt.format(se).lstrip("+")
            cells.append(cell)
        lines.append(f"| {r['name']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- the command
def load_prompts(source: str, max_prompts: int = 0) -> list[str]:
    """The ``prompt`` field of each row of a prompt file (first ``max_prompts``; 0 = all)."""
    from rlhf.data import load_rows

    if not source:
        raise UserError("evaluate: prompts: give a prompt file (jsonl/json/csv/parquet with a 'prompt' field)")
    rows = load_rows(source, fields={"prompt": "text"})
    prompts = [r["prompt"] for r in rows.rows]
    return prompts[:max_prompts] if max_prompts else prompts


def read_eval(path: str | Path) -> dict[str, Any]:
    """Read an ``eval.json`` (a file or the directory holding it)."""
    p = Path(path)
    if p.is_dir():
        p = p / EVAL_FILE
    if not p.is_file():
        raise UserError(f"no evaluation at {p}")
    return json.loads(p.read_text())


def run_evaluate(cfg: EvaluateConfig, resume: bool = False) -> dict[str, Any]:
    """Evaluate ``cfg.models`` against ``cfg.reference`` and write eval.json / eval.md / samples (see module doc)."""
    if not cfg.models:
        raise UserError("evaluate: models: give at least one model directory")
    names = cfg.model_names
    if len(set(names)) != len(names):
        raise UserError(f"evaluate: model directory names repeat ({names}); give names: one per model")
    if not cfg.exact_kl:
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
        from rl_core.infra.runs import atomic_write_text

        atomic_write_text(out / "samples" / f"{_safe(result['name'])}.jsonl",
                          "".join(json.dumps(r) + "\n" for r in rows))
        write_json(per_model / f"{_safe(result['name'])}.json",
                   {"settings": settings, "path": result["path"], "result": result})

    # 2. sample, score and measure every model
    prompts = load_prompts(cfg.prompts, cfg.max_prompts)
    t0 = time.perf_counter()
    results = evaluate_models(cfg.models, names, cfg.reference_dir, prompts, cfg=cfg, cached=cached,
                              on_result=save_one)

    # 3. eval.json and the table
    table = metrics_table(results)
    report = {"settings": settings, "reference": cfg.reference_dir, "num_prompts": len(prompts),
              "exact_kl": cfg.exact_kl, "models": results, "runtime_s": round(time.perf_counter() - t0, 2)}
    write_json(out / EVAL_FILE, report)
    from rl_core.infra.runs import atomic_write_text

    atomic_write_text(out / TABLE_FILE, table)
    print(table, flush=True)
    return report


def _safe(name: str) -> str:
    """A file name for a model name (``ppo@20`` stays readable; path separators do not)."""
    return "".join(c if c.isalnum() or c in "-_.@" else "_" for c in name)
