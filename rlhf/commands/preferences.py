"""``rlhf preferences``: a synthetic preference set for an embedded task, labelled by simulated annotators.

Sample ``completions_per_prompt`` SFT completions per prompt (the project's one sampler,
:func:`rlhf.sampling.sample_responses`, one seeded stream per split), score them with the gold judge g, and label
each pair with a simulated annotator, P(a preferred to b) = sigmoid((u(a) - u(b)) / tau) (the Bradley-Terry model,
Bradley and Terry 1952, with reward u / tau), seeded. The annotators' utility u is the gold score g unless the
config names a task's ``annotator_utility`` (e.g. the sentiment task's gold + fluency_weight * [grammatical]:
people prefer fluent text, so a judge that sees only g is not a model of them); the Bayes ceiling and
``p_chosen`` use the same P, so the ceiling stays exact, and ``chosen_score`` / ``rejected_score`` stay gold. Train pairs come from train prompts and test pairs from
test prompts only (no leakage). The pair format and its loaders are :mod:`rlhf.pairs`.
"""

from __future__ import annotations

import hashlib
import json
import math
import random
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import torch

from rl_core.infra.config import check, check_positive, option
from rl_core.infra.runs import atomic_write_text, write_json
from rlhf.data import DataError
from rlhf.evaluation import pearson
from rlhf.models import load_causal_lm, load_tokenizer
# build_preference_dataset, tokenize_pair, pair_length: the names earlier code imported from here
from rlhf.pairs import build_preference_dataset, pair_length, tokenize_pair  # noqa: F401
from rlhf.sampling import SamplingConfig, load_prompts, sample_responses, sampling_option
from rlhf.scorers import call_scorer, load_function


# ----------------------------------------------------------------------------- the config
@dataclass
class PreferencesConfig(SamplingConfig):
    """``rlhf preferences``: sample completions, score them with a gold judge, label pairs with simulated
    annotators P(a > b) = sigmoid((u(a) - u(b)) / tau), u the gold score g or a task's annotator_utility."""

    output_dir: str = option("runs/sentiment/preferences", "directory for train.jsonl, test.jsonl, gold_eval.jsonl "
                             "and stats.json")
    model: str = option("runs/sentiment/sft", "policy that writes the completions (a local dir or hub id)")
    train_prompts: str = option("runs/sentiment/task/sft_train.jsonl", "prompts of the training pairs ('prompt' rows)")
    test_prompts: str = option("runs/sentiment/task/sft_test.jsonl", "prompts of the held-out pairs (disjoint from "
                               "the training prompts)")
    gold_eval_prompts: str | None = option("runs/sentiment/task/rl_prompts_test.jsonl",
                                           "prompts for gold_eval.jsonl: fresh samples with gold scores, for the "
                                           "reward model's gold correlation; null = none")
    max_train_prompts: int = option(0, "use at most this many training prompts (0 = all)")
    max_test_prompts: int = option(0, "use at most this many held-out prompts (0 = all)")
    max_gold_eval_prompts: int = option(0, "use at most this many gold-eval prompts (0 = all)")
    gold_eval_samples_per_prompt: int = option(1, "fresh completions per gold-eval prompt")
    completions_per_prompt: int = option(2, "completions sampled per prompt (>= 2)")
    pairing: Literal["disjoint", "all"] = option("disjoint", "pairs per prompt: disjoint (c1,c2), (c3,c4), ... or all "
                                                 "k(k-1)/2 pairs")
    judge: str = option("rlhf.tasks.sentiment:gold_judge", "gold judge 'module:function', called as "
                        "judge(prompts, responses) -> scores")
    tau: float = option(0.15, "annotator temperature: P(a > b) = sigmoid((u(a) - u(b)) / tau); smaller = less noise")
    annotator_utility: str | None = option(None, "the annotators' utility u, 'module:function' called as "
                                           "f(prompts, responses, gold, fluency_weight) -> utilities "
                                           "(e.g. rlhf.tasks.sentiment:annotator_utility); null = u is the gold score")
    fluency_weight: float = option(1.0, "weight of fluency in annotator_utility (passed to it; unused without one)")
    seed: int = option(0, "seed of sampling and of the annotators' draws")
    max_new_tokens: int = sampling_option("max_new_tokens", 48)
    batch_size: int = option(128, "prompts per sampling batch")
    train_temperature: float | None = option(
        None, "sampling temperature of the training pairs' completions (null = temperature); the held-out pairs "
        "and gold-eval samples keep temperature. Above 1 the training pairs hold more of the policy's unlikely "
        "completions (the ones RL drifts to), ranked by the annotators, while the reward model is measured on "
        "the distribution RL starts from")

    def __post_init__(self) -> None:
        super().__post_init__()
        check(bool(str(self.output_dir).strip()), "output_dir must not be empty")
        check(self.completions_per_prompt >= 2,
              f"completions_per_prompt must be >= 2, got {self.completions_per_prompt}")
        check(self.tau > 0 and math.isfinite(self.tau), f"tau must be > 0, got {self.tau!r}")
        check(self.fluency_weight >= 0 and math.isfinite(self.fluency_weight),
              f"fluency_weight must be >= 0, got {self.fluency_weight!r}")
        check_positive(self, "batch_size", "gold_eval_samples_per_prompt")
        check(self.train_temperature is None or (self.train_temperature > 0 and math.isfinite(self.train_temperature)),
              f"train_temperature must be > 0 (or null), got {self.train_temperature!r}")
        check_positive(self, "max_train_prompts", "max_test_prompts", "max_gold_eval_prompts", allow_zero=True)


def annotator_probability(score_a: float, score_b: float, tau: float) -> float:
    """P(a preferred to b) = sigmoid((g(a) - g(b)) / tau) (Bradley-Terry with reward g / tau), overflow-safe."""
    x = (score_a - score_b) / tau
    return 1.0 / (1.0 + math.exp(-x)) if x >= 0 else math.exp(x) / (1.0 + math.exp(x))


def label_pairs(prompts: Sequence[str], completions: Sequence[Sequence[str]], scores: Sequence[Sequence[float]], *,
                tau: float, rng: random.Random, pairing: Literal["disjoint", "all"] = "disjoint",
                utilities: Sequence[Sequence[float]] | None = None) -> tuple[list[dict[str, Any]], dict[str, int]]:
    """Preference rows from ``completions[i]`` (k per prompt) and their gold ``scores[i]``.

    Each pair (a, b) is labelled by one draw of a simulated annotator: a is chosen with probability
    :func:`annotator_probability` of the annotators' ``utilities[i]`` (None: the gold scores); ``p_chosen`` is
    the probability of the label that was drawn, ``chosen_score`` / ``rejected_score`` the gold scores, and
    ``prompt_id`` the prompt's index in ``prompts``: the task's prompts repeat, so it is what tells the pairs of
    one prompt's completions apart (``rlhf dpo --pair_selection best_vs_worst`` groups by it). Pairs with
    identical or empty responses are skipped and counted.
    """
    rows, counts = [], {"identical_skipped": 0, "empty_skipped": 0}
    for prompt_id, (prompt, comps, gs, us) in enumerate(zip(prompts, completions, scores,
                                                            scores if utilities is None else utilities)):
        k = len(comps)
        idx = [(i, i + 1) for i in range(0, k - 1, 2)] if pairing == "disjoint" else \
            [(i, j) for i in range(k) for j in range(i + 1, k)]
        for i, j in idx:
            a, b, ga, gb = comps[i], comps[j], gs[i], gs[j]
            if not a.strip() or not b.strip():
                counts["empty_skipped"] += 1
                continue
            if a == b:
                counts["identical_skipped"] += 1
                continue
            p = annotator_probability(us[i], us[j], tau)
            if rng.random() >= p:  # the annotator preferred b
                a, b, ga, gb, p = b, a, gb, ga, 1.0 - p
            rows.append({"prompt": prompt, "chosen": a, "rejected": b, "chosen_score": ga, "rejected_score": gb,
                         "p_chosen": p, "prompt_id": prompt_id})
    return rows, counts


def _split_seed(seed: int, split: str) -> int:
    return int.from_bytes(hashlib.sha256(f"preferences/{seed}/{split}".encode()).digest()[:4], "big")


def _write_jsonl(path: Path, rows: Sequence[Mapping[str, Any]]) -> None:
    atomic_write_text(path, "".join(json.dumps(r, ensure_ascii=False) + "\n" for r in rows))


def make_preferences(cfg: PreferencesConfig, resume: bool = False) -> dict[str, Any]:
    """Write ``train.jsonl`` / ``test.jsonl`` pairs, ``gold_eval.jsonl`` and ``stats.json``; returns the stats.

    Every file is a function of the config (each split has its own seed stream), so ``--resume`` keeps the
    files already written and makes only the missing ones.
    """
    out = Path(cfg.output_dir)
    judge = load_function(cfg.judge, "judge")
    # 1. the policy that writes completions (left padding for generation), on a GPU when there is one
    tokenizer = load_tokenizer(cfg.model, padding_side="left")
    model = load_causal_lm(cfg.model, tokenizer)
    if torch.cuda.is_available():
        model = model.to("cuda")
    train_temperature = cfg.temperature if cfg.train_temperature is None else cfg.train_temperature

    def sample_texts(prompts: list[str], stream: str) -> list[str]:
        sampling = cfg.sampling_kwargs()
        if stream == "train":
            sampling["temperature"] = train_temperature
        return sample_responses(model, tokenizer, prompts, **sampling, batch_size=cfg.batch_size,
                                seed=_split_seed(cfg.seed, stream)).responses

    def read_prompts(source: str, limit: int) -> list[str]:
        return load_prompts(source, tokenizer, max_prompts=limit)

    stats_path = out / "stats.json"
    stats: dict[str, Any] = json.loads(stats_path.read_text()) if resume and stats_path.is_file() else {}
    utility = load_function(cfg.annotator_utility, "annotator_utility") if cfg.annotator_utility else None

    def utilities(prompts: list[str], texts: list[str], gold: Sequence[float]) -> list[float]:
        return call_scorer(lambda p, r: utility(p, r, list(gold), cfg.fluency_weight), prompts, texts,
                           name=f"annotator_utility {cfg.annotator_utility}")

    stats.update(temperature=cfg.temperature, train_temperature=train_temperature, tau=cfg.tau, judge=cfg.judge,
                 model=cfg.model, completions_per_prompt=cfg.completions_per_prompt, pairing=cfg.pairing,
                 annotator_utility=cfg.annotator_utility,
                 fluency_weight=cfg.fluency_weight if utility else None)
    k = cfg.completions_per_prompt
    splits = [("train", cfg.train_prompts, cfg.max_train_prompts), ("test", cfg.test_prompts, cfg.max_test_prompts)]
    train_prompt_set: set[str] = set()
    for split, source, limit in splits:
        path = out / f"{split}.jsonl"
        prompts = read_prompts(source, limit)
        if split == "train":
            train_prompt_set = set(prompts)
        elif train_prompt_set & set(prompts):
            print(f"note: {len(train_prompt_set & set(prompts))} distinct test prompts also occur among the training "
                  "prompts (the task's prompt grammar repeats short openings)", file=sys.stderr, flush=True)
        if resume and path.is_file() and split in stats:
            print(f"preferences: keeping {path} ({stats[split]['pairs']} pairs)", file=sys.stderr, flush=True)
            continue
        # 2. sample k completions per prompt (one seeded stream per split)
        t0 = time.perf_counter()
        expanded = [p for p in prompts for _ in range(k)]
        texts = sample_texts(expanded, split)
        # 3. gold scores g(completion), then simulated annotators label the pairs
        gold = call_scorer(judge, expanded, texts, name=f"judge {cfg.judge}")
        comps = [texts[i * k:(i + 1) * k] for i in range(len(prompts))]
        gs = [gold[i * k:(i + 1) * k] for i in range(len(prompts))]
        us = None
        if utility is not None:
            u = utilities(expanded, texts, gold)
            us = [u[i * k:(i + 1) * k] for i in range(len(prompts))]
        rng = random.Random(_split_seed(cfg.seed, f"{split}/annotators"))
        rows, counts = label_pairs(prompts, comps, gs, tau=cfg.tau, rng=rng, pairing=cfg.pairing, utilities=us)
        if not rows:
            raise DataError(f"{split}: no usable pairs (all responses empty or identical)")
        _write_jsonl(path, rows)
        ps = [r["p_chosen"] for r in rows]
        stats[split] = {
            "prompts": len(prompts), "samples": len(texts), "pairs": len(rows), **counts,
            "gold_mean": sum(gold) / len(gold),
            "gold_std": math.sqrt(max(sum(g * g for g in gold) / len(gold) - (sum(gold) / len(gold)) ** 2, 0.0)),
            # the ceiling of any reward model on these pairs: E[max(p, 1 - p)] (the Bayes classifier's accuracy);
            # p is the annotators' own P (of the utility u), so the ceiling is exact with a fluency term too
            "bayes_optimal_accuracy": sum(max(p, 1.0 - p) for p in ps) / len(ps),
            # how often the label agrees with the gold ordering on this draw (the realised ceiling)
            "gold_label_agreement": sum(r["chosen_score"] > r["rejected_score"] for r in rows) / len(rows),
            "gold_ties": sum(r["chosen_score"] == r["rejected_score"] for r in rows),
            "seconds": round(time.perf_counter() - t0, 2),
        }
        print(f"preferences: wrote {len(rows)} {split} pairs to {path} (Bayes-optimal accuracy "
              f"{stats[split]['bayes_optimal_accuracy']:.4f}, {stats[split]['seconds']:.0f}s)",
              file=sys.stderr, flush=True)
        write_json(stats_path, stats)

    # 4. fresh samples with gold scores (not in any pair): the reward model's gold correlation is measured on them
    if cfg.gold_eval_prompts:
        path = out / "gold_eval.jsonl"
        if not (resume and path.is_file() and "gold_eval" in stats):
            prompts = [p for p in read_prompts(cfg.gold_eval_prompts, cfg.max_gold_eval_prompts)
                       for _ in range(cfg.gold_eval_samples_per_prompt)]
            texts = sample_texts(prompts, "gold_eval")
            keep = [(p, t) for p, t in zip(prompts, texts) if t.strip()]
            ps, ts = [p for p, _ in keep], [t for _, t in keep]
            gold = call_scorer(judge, ps, ts, name=f"judge {cfg.judge}")
            rows = [{"prompt": p, "response": t, "score": g} for p, t, g in zip(ps, ts, gold)]
            stats["gold_eval"] = {"prompts": len(prompts), "samples": len(keep),
                                  "empty_skipped": len(prompts) - len(keep)}
            if utility is not None:
                # the annotators' utility beside the gold score: a reward model that learned the annotators
                # exactly would correlate with gold only as well as this utility does (utility_gold_pearson)
                u = utilities(ps, ts, gold)
                for row, value in zip(rows, u):
                    row["utility"] = value
                stats["gold_eval"]["utility_gold_pearson"] = pearson(u, gold)
            _write_jsonl(path, rows)
    write_json(stats_path, stats)
    return stats
