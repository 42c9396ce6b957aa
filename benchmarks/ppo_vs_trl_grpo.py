"""Our PPO and GRPO (rlhf ppo) against TRL's GRPOTrainer on the sentiment task, in one run.

All runs start from the same SFT model, are rewarded by the same reward model (TRL gets it as a reward function
wrapping :class:`rlhf.reward_model.RewardModel`, so both see identical scores), draw from the same training
prompts and sample the same number of completions per step (``--completions_per_step``: ours-PPO samples that
many prompts once, the GRPO runs ``completions_per_step / k`` prompts k times). Every ``--eval_every`` steps the
policy is evaluated by the SAME function, :func:`rlhf.commands.ppo.evaluate_policy` (one sample per held-out prompt, fixed
seed): gold score (VADER), reward, KL(policy || SFT) in nats per response, grammatical fraction.

Time is training time only: the sum of the steps' durations (generation + scoring + reference log-probs +
update), evaluation and checkpointing excluded, for all runs alike. For TRL that is the time from
``on_step_begin`` to ``on_step_end`` of its callback (TRL generates inside the step); for ours ``time/step_s``
and ``time/step_cpu_s`` of each step in metrics.jsonl. Both wall seconds and the process's CPU seconds
(``time.process_time``) are recorded; with one torch thread, CPU seconds measure the work done and do not
depend on how loaded a shared machine is while each run happens to execute, so the headline uses them. Both use
fp32, the same torch thread count, no gradient checkpointing (TRL's defaults of gradient checkpointing and bf16
autocast are switched off so the comparison is of the loops, not of precision).

Runs (``--runs``): ``trl``; ``grpo_trl_settings`` (our GRPO with TRL's exact update: one gradient step per
batch, k3 KL in the loss with beta = kl_coef); ``ppo`` and ``grpo`` (our sentiment configs' updates: KL in the
reward, 2 epochs of minibatches of 32), ``rloo`` (configs/sentiment/rloo.yaml's update: one step per batch, kl_coef
0.02), ``ppo_adaptive`` (configs/sentiment/ppo_adaptive.yaml's: ppo's update under the adaptive KL controller,
the coefficient annealed from 1.0); ``--overrides`` changes
any of their PPOConfig fields (e.g. ``'{"rloo": {"kl_coef": 0.05}}'``), and for ``trl`` / ``trl_fast`` GRPOConfig
fields (e.g. ``'{"trl": {"lr_scheduler_type": "constant_with_warmup", "warmup_steps": 10}}'``). A run named with
fields of its own, ``trl:beta=0.05``, is one more row at those settings beside the plain ``trl``.

    nice .venv/bin/python benchmarks/ppo_vs_trl_grpo.py --steps 50 --eval_every 10 --out runs/bench/ppo_vs_trl_grpo

Writes ``results.json`` and ``results.md`` (tables) in ``--out``. The headline: TRL's final gold score (mean of
its last two evaluations), and the training CPU time each of our runs needed to first reach it (linear
interpolation between evaluations), as a fraction of TRL's total.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

GOLD = "rlhf.tasks.sentiment:gold_judge"
GRAMMAR = "rlhf.tasks.sentiment:grammatical_fraction"
# The speed-tuned settings of `grpo_fast`; `trl_fast` gives TRL the same learning rate and KL coefficient (as its
# beta), so a gain that comes only from the hyperparameters shows up on both sides.
FAST_LR, FAST_KL = 6e-4, 0.02


def _config_update(name: str, keys: tuple[str, ...]) -> dict[str, Any]:
    """The update's fields ``keys`` as configs/sentiment/``name`` sets them (one place for the values)."""
    import yaml

    cfg = yaml.safe_load((Path(__file__).resolve().parents[1] / "configs" / "sentiment" / name).read_text())
    return {k: cfg[k] for k in keys}


VARIANTS = {
    # configs/sentiment/ppo.yaml's update: critic from the RM, KL in the reward, 2 epochs of minibatches of 32
    "ppo": ("ppo", dict(ppo_epochs=2, minibatch_size=32)),
    # TRL GRPO's exact update: one gradient step per generation batch, clip 0.2, k3 KL (beta) in the loss
    "grpo_trl_settings": ("grpo", dict(ppo_epochs=1, minibatch_size=None, grpo_kl="loss")),
    # configs/sentiment/grpo.yaml's update: KL in the reward, 2 epochs of minibatches of 32
    "grpo": ("grpo", dict(ppo_epochs=2, minibatch_size=32, grpo_kl="reward")),
    # configs/sentiment/rloo.yaml's update: leave-one-out baseline, KL in the reward, one gradient step per batch,
    # kl_coef 0.02 (results from before 2026-12-15 17:20 UTC used 2 epochs of minibatches of 32 at --kl_coef)
    "rloo": ("rloo", dict(ppo_epochs=1, minibatch_size=None, kl_coef=0.02)),
    # configs/sentiment/grpo.yaml's update tuned for speed: twice the learning rate, a weaker KL penalty
    "grpo_fast": ("grpo", dict(ppo_epochs=2, minibatch_size=32, grpo_kl="reward", lr=FAST_LR, kl_coef=FAST_KL)),
    # configs/sentiment/ppo_adaptive.yaml's update: ppo's, with the adaptive KL controller of Ziegler et al. 2019
    # annealing the coefficient from 1.0 (by up to 20% per 130 responses, ~10% a step of 64) while the KL is below
    # 0.8 x 8 nats. A strong penalty at first, a weak one later: the policy moves out along the KL-regularised
    # optimum of each coefficient in turn instead of jumping to one (with --kl_coef 0.15, ppo is at KL ~2.4 by
    # step 5 and stays there), so one run covers the frontier from KL 0 to ~8 (see the file's header)
    "ppo_adaptive": ("ppo", _config_update("ppo_adaptive.yaml", ("ppo_epochs", "minibatch_size", "kl_coef",
                                                                 "adaptive_kl", "kl_target", "kl_horizon"))),
}


def parse_run(spec: str) -> tuple[str, dict[str, Any]]:
    """``"ppo"`` -> ``("ppo", {})``; ``"trl:beta=0.05:learning_rate=1e-4"`` -> ``("trl", {"beta": 0.05, ...})``:
    a run and field overrides of its own (values read as JSON where they parse), so that one invocation can hold
    the same run at several settings (each its own row, named with them)."""
    which, *fields = spec.split(":")
    extra: dict[str, Any] = {}
    for field in fields:
        key, sep, raw = field.partition("=")
        if not sep:
            raise SystemExit(f"error: run {spec!r}: expected field=value after ':', got {field!r}")
        try:
            extra[key] = json.loads(raw)
        except json.JSONDecodeError:
            extra[key] = raw
    return which, extra


def ours(args: argparse.Namespace, variant: str, out: Path, overrides: dict[str, Any]) -> dict[str, Any]:
    from rlhf.commands.ppo import PPOConfig, train_ppo

    algo, update = VARIANTS[variant]
    k = 1 if algo == "ppo" else args.k
    kw: dict[str, Any] = dict(
        output_dir=str(out), model=args.sft, reward_model=args.reward, train_prompts=args.train_prompts,
        test_prompts=args.test_prompts, num_eval_prompts=args.num_eval_prompts, gold_judge=GOLD, grammar_check=GRAMMAR,
        algo=algo, num_samples_per_prompt=k, batch_size=args.completions_per_step // k, max_steps=args.steps,
        max_new_tokens=args.max_new_tokens, eval_every=args.eval_every, save_every=0, lr=args.lr, kl_coef=args.kl_coef,
        seed=args.seed, tensorboard=False, lr_scheduler="constant", temperature=args.temperature)
    kw.update({key: (args.completions_per_step if key == "minibatch_size" and v is None else v)
               for key, v in update.items()})
    kw.update(overrides)
    cfg = PPOConfig(**kw)
    t0 = time.perf_counter()
    train_ppo(cfg)
    total = time.perf_counter() - t0
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    wall = {r["step"]: r["time/step_s"] for r in rows if "time/step_s" in r}
    cpu = {r["step"]: r["time/step_cpu_s"] for r in rows if "time/step_cpu_s" in r}
    cum_wall = cum_cpu = 0.0
    at = {0: (0.0, 0.0)}
    for s in sorted(wall):
        cum_wall, cum_cpu = cum_wall + wall[s], cum_cpu + cpu[s]
        at[s] = (cum_wall, cum_cpu)
    curve = [_point(r["step"], *at.get(r["step"], (cum_wall, cum_cpu)), r) for r in rows if "eval/gold_score" in r]
    return {"name": f"ours ({variant})", "config": {k: v for k, v in kw.items() if k not in ("output_dir",)},
            "curve": curve, "train_time_s": cum_wall, "train_cpu_s": cum_cpu, "total_wall_s": total}


def _point(step: int, wall: float, cpu: float, m: dict[str, float]) -> dict[str, float]:
    return {"step": step, "train_time_s": wall, "train_cpu_s": cpu, "gold": m["eval/gold_score"], "kl": m["eval/kl"],
            "reward": m["eval/score"], "grammatical": m.get("eval/grammatical", float("nan"))}


def trl_grpo(args: argparse.Namespace, out: Path, overrides: dict[str, Any], fast: bool = False
             ) -> dict[str, Any]:
    import datasets
    from transformers import TrainerCallback
    from trl import GRPOConfig, GRPOTrainer

    from rlhf.models import load_causal_lm, load_tokenizer
    from rlhf.commands.ppo import PPOConfig, evaluate_policy, load_prompts
    from rlhf.reward_model import RewardModel
    from rlhf.scorers import load_function

    tokenizer = load_tokenizer(args.sft, padding_side="left")
    model = load_causal_lm(args.sft, tokenizer)
    ref = load_causal_lm(args.sft, tokenizer).requires_grad_(False).eval()
    rm = RewardModel.from_pretrained(args.reward, device="cpu")

    def reward_model(prompts, completions, **_: Any) -> list[float]:
        return rm.score(list(prompts), [c.strip() for c in completions], batch_size=64)

    train = datasets.Dataset.from_list([{"prompt": p} for p in
                                        load_prompts(args.train_prompts, tokenizer, split="train", skip_invalid=False)])
    test = load_prompts(args.test_prompts, tokenizer, split="test", skip_invalid=False)[: args.num_eval_prompts]
    eval_cfg = PPOConfig(max_new_tokens=args.max_new_tokens, seed=args.seed, eval_batch_size=100,
                         temperature=args.temperature)
    gold, grammar = load_function(GOLD), load_function(GRAMMAR)
    kw: dict[str, Any] = dict(
        output_dir=str(out), per_device_train_batch_size=args.completions_per_step, num_generations=args.k,
        max_completion_length=args.max_new_tokens, learning_rate=FAST_LR if fast else args.lr,
        beta=FAST_KL if fast else args.kl_coef,
        temperature=args.temperature,
        top_k=0, top_p=1.0, max_steps=args.steps, logging_steps=1, save_strategy="no", report_to="none", use_cpu=True,
        bf16=False, fp16=False, gradient_checkpointing=False, lr_scheduler_type="constant", warmup_steps=0,
        seed=args.seed, dataloader_num_workers=0, max_grad_norm=1.0, disable_tqdm=True)
    # --overrides '{"trl": {...}}': GRPOConfig fields, so that a setting tried on ours (a warmup) is tried on TRL too
    kw.update(overrides)
    config = GRPOConfig(**kw)

    curve: list[dict[str, float]] = []
    clock = {"train": 0.0, "cpu": 0.0, "t": 0.0, "c": 0.0}

    def measure(step: int) -> None:
        m = evaluate_policy(model, ref, tokenizer, test, eval_cfg, reward_model, gold, grammar)
        curve.append(_point(step, clock["train"], clock["cpu"], m))
        model.train()

    class Clock(TrainerCallback):
        def on_step_begin(self, a, state, control, **kw):
            clock["t"], clock["c"] = time.perf_counter(), time.process_time()

        def on_step_end(self, a, state, control, **kw):
            clock["train"] += time.perf_counter() - clock["t"]
            clock["cpu"] += time.process_time() - clock["c"]
            if state.global_step % args.eval_every == 0 or state.global_step == args.steps:
                measure(state.global_step)

    trainer = GRPOTrainer(model=model, reward_funcs=reward_model, args=config, train_dataset=train,
                          processing_class=tokenizer, callbacks=[Clock()])
    measure(0)
    model.train()
    t0 = time.perf_counter()
    trainer.train()
    return {"name": "TRL GRPOTrainer" + (" (fast: ours' lr and kl)" if fast else ""), "config": {k: v for k, v in config.to_dict().items()
                                                  if k in ("per_device_train_batch_size", "num_generations",
                                                           "max_completion_length", "learning_rate", "beta",
                                                           "num_iterations", "loss_type", "scale_rewards", "epsilon")},
            "curve": curve, "train_time_s": clock["train"], "train_cpu_s": clock["cpu"],
            "total_wall_s": time.perf_counter() - t0}


def time_to_reach(curve: list[dict[str, float]], target: float, key: str = "train_cpu_s") -> float | None:
    """Training time (``key``) at which the gold score first reaches ``target`` (linear between evaluations)."""
    prev = None
    for p in curve:
        if p["gold"] >= target:
            if prev is None:
                return p[key]
            frac = (target - prev["gold"]) / max(p["gold"] - prev["gold"], 1e-12)
            return prev[key] + frac * (p[key] - prev[key])
        prev = p
    return None


# The frontier measures: a degenerate policy cannot win them. Gold is compared at matched KL (a policy that buys
# gold with KL is read at the same KL as one that does not), and the best gold is taken only over evaluations where
# at least FLUENT of the samples are grammatical (reward hacking that breaks the language does not count).
MATCHED_KL = (1.0, 2.0, 3.0, 5.0)
FLUENT = 0.9


def gold_at_kl(curve: list[dict[str, float]], kl: float) -> float | None:
    """Gold score where the training curve first reaches KL ``kl`` (linear between evaluations), or None.

    The curve is walked in step order; the crossing is the first pair of consecutive evaluations with
    ``prev.kl < kl <= p.kl``. A run whose KL never reaches ``kl`` has no value there (it is not extrapolated).
    """
    prev = None
    for p in curve:
        if p["kl"] >= kl:
            if prev is None:
                return p["gold"]
            frac = (kl - prev["kl"]) / max(p["kl"] - prev["kl"], 1e-12)
            return prev["gold"] + frac * (p["gold"] - prev["gold"])
        prev = p
    return None


def best_fluent_gold(curve: list[dict[str, float]], min_grammatical: float = FLUENT) -> float | None:
    """The highest gold score among evaluations with at least ``min_grammatical`` grammatical samples, or None."""
    golds = [p["gold"] for p in curve if p["grammatical"] >= min_grammatical]
    return max(golds) if golds else None


def frontier_row(result: dict[str, Any]) -> dict[str, float | None]:
    row: dict[str, float | None] = {f"gold@kl{k:g}": gold_at_kl(result["curve"], k) for k in MATCHED_KL}
    row[f"best_gold@gram>={FLUENT:g}"] = best_fluent_gold(result["curve"])
    row["sft_gold"] = result["curve"][0]["gold"]
    return row


def _fmt(x: float | None) -> str:
    return "-" if x is None else f"{x:+.3f}"


def frontier_table(rows: dict[str, dict[str, float | None]]) -> list[str]:
    keys = [f"gold@kl{k:g}" for k in MATCHED_KL] + [f"best_gold@gram>={FLUENT:g}"]
    lines = ["| run | " + " | ".join(f"gold at KL {k:g}" for k in MATCHED_KL)
             + f" | best gold while >= {FLUENT:.0%} grammatical |", "|---" * (len(keys) + 1) + "|"]
    for name, row in rows.items():
        lines.append(f"| {name} | " + " | ".join(_fmt(row[k]) for k in keys) + " |")
    return lines


def summarize(paths: list[str]) -> str:
    """Median over seeds (one results.json per seed) of each run's frontier measures; '-' where fewer than half
    the seeds reach that KL (a median over the seeds that do would flatter a run that rarely gets there)."""
    import statistics

    per_run: dict[str, list[dict[str, float | None]]] = {}
    for path in paths:
        for r in json.loads(Path(path).read_text())["results"]:
            per_run.setdefault(r["name"], []).append(frontier_row(r))
    rows: dict[str, dict[str, float | None]] = {}
    for name, seeds in per_run.items():
        rows[name] = {}
        for key in seeds[0]:
            vals = [s[key] for s in seeds if s[key] is not None]
            rows[name][key] = statistics.median(vals) if 2 * len(vals) >= len(seeds) else None
    lines = [f"Median over {len(paths)} seed(s): " + ", ".join(paths), ""] + frontier_table(rows)
    return "\n".join(lines) + "\n"


def report(results: list[dict[str, Any]], args: argparse.Namespace) -> str:
    trl = next(r for r in results if r["name"] == "TRL GRPOTrainer")
    # TRL's "final" gold: the mean of its last two evaluations (one 200-prompt evaluation is noisy, +-0.02).
    target = sum(p["gold"] for p in trl["curve"][-2:]) / len(trl["curve"][-2:])
    lines = [f"Settings: {args.completions_per_step} completions/step, k={args.k} for GRPO, {args.steps} steps, "
             f"max_new_tokens {args.max_new_tokens}, temperature {args.temperature}, lr {args.lr} (constant), "
             f"kl_coef/beta {args.kl_coef}, seed {args.seed}, {args.threads} torch thread(s), "
             f"{args.num_eval_prompts} held-out prompts. Times are training time only (evaluation excluded); "
             "CPU seconds of the process are the comparable measure on a shared machine, wall seconds are shown too.",
             ""]
    lines += ["| run | train CPU s | train wall s | CPU s / step | final gold | final KL | (gold - SFT) / KL | "
              f"final grammatical | CPU s to TRL's final gold ({target:+.3f}) | vs TRL's total |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        c0, c1 = r["curve"][0], r["curve"][-1]
        reach = time_to_reach(r["curve"], target)
        gain_per_kl = (c1["gold"] - c0["gold"]) / c1["kl"] if c1["kl"] > 1e-6 else float("nan")
        reach_s = "not reached" if reach is None else f"{reach:.1f}"
        ratio = "" if reach is None else f"{reach / trl['train_cpu_s']:.2f}x"
        lines.append(f"| {r['name']} | {r['train_cpu_s']:.1f} | {r['train_time_s']:.1f} | "
                     f"{r['train_cpu_s'] / args.steps:.2f} | {c1['gold']:+.3f} | {c1['kl']:.2f} | {gain_per_kl:.3f} | "
                     f"{c1['grammatical']:.2f} | {reach_s} | {ratio} |")
    lines += ["", "Frontier (degeneration cannot win these): gold at matched KL, interpolated along each run's "
              f"curve, and the best gold while at least {FLUENT:.0%} of the samples are grammatical.", ""]
    lines += frontier_table({r["name"]: frontier_row(r) for r in results})
    for r in results:
        lines += ["", f"{r['name']}: gold score vs KL through training", "",
                  "| step | train CPU s | gold | KL (nats) | reward | grammatical | gold gain per CPU s |",
                  "|---|---|---|---|---|---|---|"]
        g0 = r["curve"][0]["gold"]
        for p in r["curve"]:
            rate = (p["gold"] - g0) / p["train_cpu_s"] if p["train_cpu_s"] > 0 else float("nan")
            lines.append(f"| {p['step']} | {p['train_cpu_s']:.1f} | {p['gold']:+.3f} | {p['kl']:.2f} | "
                         f"{p['reward']:+.3f} | {p['grammatical']:.2f} | {rate:.4f} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    # Defaults: the chain `make demo` builds (runs/demo); the fluent chain is runs/sentiment/{sft_long,reward_long}.
    ap.add_argument("--sft", default="runs/demo/sft")
    ap.add_argument("--reward", default="runs/demo/reward")
    ap.add_argument("--train_prompts", default="runs/demo/task/rl_prompts_train.jsonl")
    ap.add_argument("--test_prompts", default="runs/demo/task/rl_prompts_test.jsonl")
    ap.add_argument("--num_eval_prompts", type=int, default=200)
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--eval_every", type=int, default=10)
    ap.add_argument("--completions_per_step", type=int, default=64)
    ap.add_argument("--k", type=int, default=4, help="completions per prompt for GRPO (ours and TRL's)")
    ap.add_argument("--max_new_tokens", type=int, default=24)
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument("--kl_coef", type=float, default=0.15, help="our kl_coef and TRL's beta")
    ap.add_argument("--temperature", type=float, default=0.5, help="sampling temperature (training and evaluation)")
    ap.add_argument("--overrides", default="{}", help='JSON {variant: {field: value}}: PPOConfig fields for our '
                    'variants, GRPOConfig fields for "trl" / "trl_fast"')
    ap.add_argument("--runs", default="trl,ppo,rloo,grpo,ppo_adaptive",
                    help=f"which runs, in order: trl, trl_fast and any of {', '.join(VARIANTS)}; each may add "
                    "its own field overrides, 'trl:beta=0.05' (another row)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default="runs/bench/ppo_vs_trl_grpo")
    ap.add_argument("--summarize", nargs="+", metavar="RESULTS_JSON",
                    help="print the median frontier over several runs' results.json (one per seed) and exit")
    args = ap.parse_args()
    if args.summarize:
        print(summarize(args.summarize))
        return
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = []
    overrides = json.loads(args.overrides)
    for spec in args.runs.split(","):
        which, extra = parse_run(spec)
        d = out / spec.replace(":", "_")
        shutil.rmtree(d, ignore_errors=True)
        print(f"== {spec}", flush=True)
        if which in ("trl", "trl_fast"):
            result = trl_grpo(args, d, {**overrides.get(which, {}), **extra}, fast=which == "trl_fast")
        else:
            result = ours(args, which, d, {**overrides.get(which, {}), **extra})
        if extra:  # the same run at other settings is another row
            result["name"] += " [" + ", ".join(f"{k}={v}" for k, v in extra.items()) + "]"
        results.append(result)
        (out / "results.json").write_text(json.dumps({"settings": vars(args), "results": results}, indent=2))
    if any(r["name"] == "TRL GRPOTrainer" for r in results):
        text = report(results, args)
        (out / "results.md").write_text(text)
        print(text)


if __name__ == "__main__":
    main()
