"""``rlhf pipeline``: from nothing to an aligned model in one run directory, each stage skipped when up to date.

Stages, in order, each in its own subdirectory of ``output_dir`` (its ``config.yaml``, metrics, model, summary)::

    task/     rlhf task        the embedded task's data files and tokenizer
    base/     rlhf pretrain    a tiny causal LM pretrained on the task corpus
    sft/      rlhf sft         supervised fine-tuning on demonstrations
    prefs/    rlhf preferences SFT samples labelled by simulated annotators (+ the Bayes-optimal ceiling)
    reward/   rlhf reward      a Bradley-Terry reward model
    ppo/      rlhf ppo         RLHF with PPO against the reward model         (run_ppo)
    dpo/      rlhf dpo         DPO on the preference pairs                    (run_dpo)
    rloo/     rlhf ppo         algo rloo                                      (run_rloo)
    grpo/     rlhf ppo         algo grpo                                      (run_grpo)
    kto/      rlhf kto         KTO on the pairs, unpaired (chosen good, rejected bad) (run_kto)
    orpo/     rlhf dpo         loss_type orpo (reference-free)                (run_orpo)
    simpo/    rlhf dpo         loss_type simpo (reference-free)               (run_simpo)
    online_dpo/ rlhf online_dpo  pairs sampled from the policy, labelled by the reward model (run_online_dpo)
    eval/     rlhf evaluate    SFT, every policy and its intermediate models, on held-out prompts
    report.md rlhf report      tables and figures/ from the files above

:class:`PipelineConfig` holds one typed section per stage -- the stage's own config class -- so ``--sft.lr 1e-3``
or a ``sft:`` block in the YAML configures it. The paths that chain the stages (``output_dir``, ``model``, data
files) are not configurable there: :func:`stage_config` derives them from the run directory, building a NEW
config with ``dataclasses.replace`` (sections are never mutated).

Skipping and resuming (``resume=True``, which the CLI's ``--resume`` passes; ``make demo`` uses it). Each stage
directory gets ``pipeline_stage.json``: ``status`` (running/done), the ``inputs`` it was built from (the
``version`` of each upstream stage) and, once done, its own ``version``. A stage is

* **skipped** when it is done, its saved ``config.yaml`` equals the new config, its own completion file
  (``summary.json``, ``task.json``, ``stats.json``, ``eval.json``) exists and its inputs are unchanged;
* **resumed** (called with ``resume=True``) when it started with the same config and inputs but did not finish;
* otherwise **re-run from scratch** (its directory is cleared first). A re-run gives the stage a new version,
  so every stage downstream of it re-runs too.

Without ``resume`` every stage runs from scratch. The report is always redrawn (it takes a second).
Progress: one line per stage transition, ``[pipeline i/N] stage: ...`` with the elapsed time, plus each
training stage's own progress bar; ``pipeline.json`` records each stage's status and wall time.
"""

from __future__ import annotations

import dataclasses
import gc
import json
import os
import shutil
import sys
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rl_core.infra.config import ConfigError, check, option, to_dict
from rl_core.infra.runs import CONFIG_FILE, config_diff, load_config_dict, prepare_output_dir, write_json
from rlhf.engine import run_on_main
from rlhf.commands.dpo import DPOConfig
from rlhf.commands.evaluate import EvaluateConfig
from rlhf.commands.kto import KTOConfig
from rlhf.commands.online_dpo import OnlineDPOConfig
from rlhf.commands.ppo import PPOConfig
from rlhf.commands.preferences import PreferencesConfig
from rlhf.commands.report import write_report
from rlhf.commands.reward import RewardConfig
from rlhf.commands.sft import PretrainConfig, SFTConfig
from rlhf.tasks.config import TaskConfig

MARKER = "pipeline_stage.json"
STATE_FILE = "pipeline.json"
POLICIES = ("ppo", "dpo", "rloo", "grpo", "kto", "orpo", "simpo", "online_dpo")
# Stages that train on rlhf.engine: under `accelerate launch` every process runs them (data parallel); the
# others (task files, preference sampling, evaluation) run on the main process only.
DATA_PARALLEL = ("base", "sft", "reward", "ppo", "dpo", "rloo", "grpo", "kto", "orpo", "simpo", "online_dpo")


@dataclass(frozen=True)
class Stage:
    name: str  # the stage's directory under the run dir, and its PipelineConfig section
    run: str  # "module:function", called as function(cfg, resume=...)
    deps: tuple[str, ...]  # stages whose outputs this one reads
    done_file: str  # the stage's own completion file


STAGES = (
    Stage("task", "rlhf.tasks.config:write_task_files", (), "task.json"),
    Stage("base", "rlhf.commands.sft:train_pretrain", ("task",), "summary.json"),
    Stage("sft", "rlhf.commands.sft:train_sft", ("task", "base"), "summary.json"),
    Stage("prefs", "rlhf.commands.preferences:make_preferences", ("task", "sft"), "stats.json"),
    Stage("reward", "rlhf.commands.reward:train_reward", ("prefs", "sft"), "summary.json"),
    Stage("ppo", "rlhf.commands.ppo:train_ppo", ("task", "sft", "reward"), "summary.json"),
    Stage("dpo", "rlhf.commands.dpo:train_dpo", ("sft", "prefs"), "summary.json"),
    Stage("rloo", "rlhf.commands.ppo:train_ppo", ("task", "sft", "reward"), "summary.json"),
    Stage("grpo", "rlhf.commands.ppo:train_ppo", ("task", "sft", "reward"), "summary.json"),
    Stage("kto", "rlhf.commands.kto:train_kto", ("sft", "prefs"), "summary.json"),
    Stage("orpo", "rlhf.commands.dpo:train_dpo", ("sft", "prefs"), "summary.json"),
    Stage("simpo", "rlhf.commands.dpo:train_dpo", ("sft", "prefs"), "summary.json"),
    Stage("online_dpo", "rlhf.commands.online_dpo:train_online_dpo", ("task", "sft", "reward"), "summary.json"),
    Stage("eval", "rlhf.commands.evaluate:run_evaluate", ("task", "sft", "reward", *POLICIES), "eval.json"),
)
# The config section of each stage (a stage directory name is not always its section's name).
SECTION = {"task": "task", "base": "pretrain", "sft": "sft", "prefs": "preferences", "reward": "reward",
           "ppo": "ppo", "dpo": "dpo", "rloo": "rloo", "grpo": "grpo", "kto": "kto",
           "orpo": "orpo", "simpo": "simpo", "online_dpo": "online_dpo", "eval": "evaluate"}
# Fields the pipeline derives from the run directory: setting them in a section is an error (null, where a stage
# accepts it for an optional input, switches that input off).
DERIVED = {
    "task": ("output_dir",),
    "pretrain": ("output_dir", "train_data", "eval_data", "tokenizer"),
    "sft": ("output_dir", "model", "train_data", "eval_data"),
    "preferences": ("output_dir", "model", "train_prompts", "test_prompts", "gold_eval_prompts"),
    "reward": ("output_dir", "model", "train_data", "eval_data", "gold_eval_data"),
    "ppo": ("output_dir", "model", "ref_model", "reward_model", "critic_model", "train_prompts", "test_prompts"),
    "dpo": ("output_dir", "model", "train_data", "eval_data"),
    "evaluate": ("output_dir", "models", "names", "reference", "prompts", "reward_model"),
}
DERIVED["rloo"] = DERIVED["grpo"] = DERIVED["ppo"]
DERIVED["kto"] = DERIVED["orpo"] = DERIVED["simpo"] = DERIVED["dpo"]
DERIVED["online_dpo"] = ("output_dir", "model", "reward_model", "train_prompts")


@dataclass
class PipelineConfig:
    """``rlhf pipeline``: every stage's config as a section; paths between stages are derived (see module doc)."""

    output_dir: str = option("runs/pipeline", "the run directory: one subdirectory per stage, eval/, report.md")
    run_ppo: bool = option(True, "train a policy with PPO (ppo/)")
    run_dpo: bool = option(True, "train a policy with DPO (dpo/)")
    run_rloo: bool = option(False, "train a policy with RLOO (rloo/)")
    run_grpo: bool = option(False, "train a policy with GRPO (grpo/)")
    run_kto: bool = option(False, "train a policy with KTO on the unpaired preference data (kto/)")
    run_orpo: bool = option(False, "train a policy with ORPO, reference-free (orpo/)")
    run_simpo: bool = option(False, "train a policy with SimPO, reference-free (simpo/)")
    run_online_dpo: bool = option(False, "train a policy with online DPO, labels from the reward model (online_dpo/)")
    eval_intermediate: bool = option(True, "evaluate the policies' intermediate models too (the gold-vs-KL frontier)")
    task: TaskConfig = option(TaskConfig(), "the task's data sets (rlhf task)")
    pretrain: PretrainConfig = option(PretrainConfig(), "the base model (rlhf pretrain)")
    sft: SFTConfig = option(SFTConfig(), "supervised fine-tuning (rlhf sft)")
    preferences: PreferencesConfig = option(PreferencesConfig(), "preference pairs (rlhf preferences)")
    reward: RewardConfig = option(RewardConfig(), "the reward model (rlhf reward)")
    ppo: PPOConfig = option(PPOConfig(), "PPO (rlhf ppo)")
    dpo: DPOConfig = option(DPOConfig(), "DPO (rlhf dpo)")
    rloo: PPOConfig = option(PPOConfig(algo="rloo", num_samples_per_prompt=4), "RLOO (rlhf ppo, algo rloo)")
    grpo: PPOConfig = option(PPOConfig(algo="grpo", num_samples_per_prompt=4), "GRPO (rlhf ppo, algo grpo)")
    kto: KTOConfig = option(KTOConfig(), "KTO (rlhf kto)")
    orpo: DPOConfig = option(DPOConfig(loss_type="orpo", beta=0.5), "ORPO (rlhf dpo, loss_type orpo)")
    simpo: DPOConfig = option(DPOConfig(loss_type="simpo", beta=2.0, simpo_gamma=1.0), "SimPO (rlhf dpo, loss_type simpo)")
    online_dpo: OnlineDPOConfig = option(OnlineDPOConfig(), "online DPO (rlhf online_dpo)")
    # the pipeline runs the sentiment task, so its evaluation has the task's judges (rlhf evaluate has none)
    evaluate: EvaluateConfig = option(EvaluateConfig(gold_judge="rlhf.tasks.sentiment:gold_judge",
                                                     grammar="rlhf.tasks.sentiment:grammatical_fraction"),
                                      "the evaluation of SFT and every policy (rlhf evaluate)")

    def __post_init__(self) -> None:
        check(bool(str(self.output_dir).strip()), "output_dir must not be empty")
        for section, fields in DERIVED.items():
            value = getattr(self, section)
            default = type(value)()
            for f in fields:
                # null stays allowed where a stage takes it (eval_data: null = no held-out evaluation)
                if getattr(value, f) is not None and getattr(value, f) != getattr(default, f):
                    raise ConfigError(f"{section}.{f} is set by the pipeline from output_dir "
                                      f"({getattr(value, f)!r} given); remove it")
        check(self.rloo.algo == "rloo", f"rloo.algo must be rloo, got {self.rloo.algo!r}")
        check(self.grpo.algo == "grpo", f"grpo.algo must be grpo, got {self.grpo.algo!r}")
        check(self.orpo.loss_type == "orpo", f"orpo.loss_type must be orpo, got {self.orpo.loss_type!r}")
        check(self.simpo.loss_type == "simpo", f"simpo.loss_type must be simpo, got {self.simpo.loss_type!r}")

    def enabled(self, stage: str) -> bool:
        return getattr(self, f"run_{stage}", True)

    @property
    def stages(self) -> list[Stage]:
        return [s for s in STAGES if self.enabled(s.name)]


# ----------------------------------------------------------------------------- derived stage configs
def _maybe(value: Any, path: Path) -> Any:
    """A derived path for an optional input the section left enabled (``None`` stays ``None``)."""
    return None if value is None else str(path)


def policy_models(root: Path, stage: str, intermediate: bool = True) -> list[tuple[str, str]]:
    """``(name, dir)`` of a finished policy stage's models: ``stage@STEP`` per intermediate model (models/step-N,
    step 0 and the final step left out), then ``stage`` for the final model (the stage directory)."""
    out = root / stage
    steps = int(json.loads((out / "summary.json").read_text()).get("steps", 0))
    found = []
    if intermediate and (out / "models").is_dir():
        for p in sorted((out / "models").glob("step-*")):
            step = int(p.name.split("-")[1])
            if 0 < step < steps and (p / "config.json").is_file():
                found.append((f"{stage}@{step}", str(p)))
    return found + [(stage, str(out))]


def stage_config(cfg: PipelineConfig, stage: str) -> Any:
    """The config stage ``stage`` runs with: its section with every chaining path derived from the run dir."""
    r = Path(cfg.output_dir)
    task, sec = r / "task", getattr(cfg, SECTION[stage])
    replace = dataclasses.replace
    if stage == "task":
        return replace(sec, output_dir=str(task))
    if stage == "base":
        return replace(sec, output_dir=str(r / "base"), train_data=str(task / "corpus_train.jsonl"),
                       eval_data=_maybe(sec.eval_data, task / "corpus_test.jsonl"), tokenizer=str(task / "tokenizer"))
    if stage == "sft":
        return replace(sec, output_dir=str(r / "sft"), model=str(r / "base"), train_data=str(task / "sft_train.jsonl"),
                       eval_data=_maybe(sec.eval_data, task / "sft_test.jsonl"))
    if stage == "prefs":
        return replace(sec, output_dir=str(r / "prefs"), model=str(r / "sft"),
                       train_prompts=str(task / "sft_train.jsonl"), test_prompts=str(task / "sft_test.jsonl"),
                       gold_eval_prompts=_maybe(sec.gold_eval_prompts, task / "rl_prompts_test.jsonl"))
    if stage == "reward":
        gold_eval = r / "prefs" / "gold_eval.jsonl" if cfg.preferences.gold_eval_prompts else None
        return replace(sec, output_dir=str(r / "reward"), model=str(r / "sft"),
                       train_data=str(r / "prefs" / "train.jsonl"),
                       eval_data=_maybe(sec.eval_data, r / "prefs" / "test.jsonl"),
                       gold_eval_data=None if gold_eval is None else str(gold_eval))
    if stage in ("ppo", "rloo", "grpo"):
        return replace(sec, output_dir=str(r / stage), model=str(r / "sft"), ref_model=None,
                       reward_model=str(r / "reward"), critic_model=None,
                       train_prompts=str(task / "rl_prompts_train.jsonl"),
                       test_prompts=_maybe(sec.test_prompts, task / "rl_prompts_test.jsonl"))
    if stage in ("dpo", "kto", "orpo", "simpo"):
        return replace(sec, output_dir=str(r / stage), model=str(r / "sft"), train_data=str(r / "prefs" / "train.jsonl"),
                       eval_data=_maybe(sec.eval_data, r / "prefs" / "test.jsonl"))
    if stage == "online_dpo":
        return replace(sec, output_dir=str(r / stage), model=str(r / "sft"), reward_model=str(r / "reward"),
                       train_prompts=str(task / "rl_prompts_train.jsonl"))
    if stage == "eval":
        # SFT (the reference) first, then each policy's intermediate models and final model: these exist once
        # the policy stages are done, which is why this config is built right before the stage runs.
        models = [("sft", str(r / "sft"))]
        for p in POLICIES:
            if cfg.enabled(p):
                models += policy_models(r, p, cfg.eval_intermediate)
        return replace(sec, output_dir=str(r / "eval"), models=[m for _, m in models], names=[n for n, _ in models],
                       reference=str(r / "sft"), prompts=str(task / "rl_prompts_test.jsonl"),
                       reward_model=str(r / "reward"))
    raise ValueError(f"unknown stage {stage!r}")


# ----------------------------------------------------------------------------- skip / resume / run decisions
def _marker(out: Path) -> dict[str, Any]:
    try:
        return json.loads((out / MARKER).read_text())
    except (OSError, json.JSONDecodeError):
        return {}


def decide(stage: Stage, stage_cfg: Any, inputs: dict[str, str], resume: bool) -> tuple[str, str]:
    """``(action, why)``: action is ``skip``, ``resume`` or ``run`` (see the module docstring)."""
    out = Path(stage_cfg.output_dir)
    if not resume:
        return "run", "fresh run"
    if not out.is_dir() or not any(out.iterdir()):
        return "run", "not run yet"
    marker = _marker(out)
    saved = out / CONFIG_FILE
    if not saved.is_file() or not marker:
        return "run", "no record of an earlier run"
    diff = config_diff(load_config_dict(saved), to_dict(stage_cfg))
    if diff:
        shown = [d if len(d) <= 80 else d[:77] + "..." for d in diff[:3]]
        return "run", "config changed: " + ", ".join(shown) + (f" (+{len(diff) - 3} more)" if len(diff) > 3 else "")
    if marker.get("inputs") != inputs:
        changed = sorted(k for k in set(inputs) | set(marker.get("inputs", {}))
                         if inputs.get(k) != marker.get("inputs", {}).get(k))
        return "run", "upstream re-ran: " + ", ".join(changed)
    if marker.get("status") == "done" and (out / stage.done_file).is_file():
        return "skip", "up to date"
    return "resume", "interrupted earlier"


def _fmt_time(seconds: float) -> str:
    s = int(round(seconds))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


def _import(ref: str) -> Callable[..., Any]:
    import importlib

    module, attr = ref.split(":")
    return getattr(importlib.import_module(module), attr)


def run_pipeline(cfg: PipelineConfig, resume: bool = False) -> dict[str, Any]:
    """Run every enabled stage in order (skipping, resuming or re-running each, see the module doc), then the
    report. Returns the state written to ``output_dir/pipeline.json``.

    Under ``accelerate launch`` (docs/distributed.md) the training stages (:data:`DATA_PARALLEL`) run on every
    process; the main process alone makes the skip/resume/run decisions, writes the bookkeeping files and runs
    the other stages and the report, and the others wait for it (:func:`rlhf.engine.run_on_main`).
    """
    root = Path(cfg.output_dir)
    root.mkdir(parents=True, exist_ok=True)
    stages = cfg.stages
    n = len(stages) + 1  # + the report
    t_start = time.perf_counter()
    versions: dict[str, str] = {}
    state: dict[str, Any] = {"output_dir": str(root), "stages": [], "seconds": 0.0}
    is_main = int(os.environ.get("RANK", "0") or 0) == 0

    def say(i: int, name: str, text: str) -> None:
        if is_main:
            print(f"[pipeline {i}/{n}] {name}: {text} (elapsed {_fmt_time(time.perf_counter() - t_start)})",
                  file=sys.stderr, flush=True)

    for i, stage in enumerate(stages, 1):
        # 1. this stage's config, derived from the run dir, and the versions of what it reads
        stage_cfg = stage_config(cfg, stage.name)
        out = Path(stage_cfg.output_dir)
        inputs = {d: versions[d] for d in stage.deps if d in versions}

        def begin() -> tuple[str, str, dict[str, Any]]:
            action, why = decide(stage, stage_cfg, inputs, resume)
            if action == "skip":
                return action, why, _marker(out)
            # 2. a fresh stage starts from an empty directory; a resumed one keeps its checkpoints
            if action == "run" and out.exists():
                shutil.rmtree(out)
            prepare_output_dir(out, stage_cfg, resume=action == "resume")
            write_json(out / MARKER, {"stage": stage.name, "status": "running", "inputs": inputs})
            return action, why, {}

        action, why, marker = run_on_main(begin)
        if action == "skip":
            versions[stage.name] = marker["version"]
            say(i, stage.name, f"skipped ({why})")
            # the times of the run that made the outputs, so the report still shows what each stage costs
            state["stages"].append({"name": stage.name, "status": "skipped", "seconds": marker.get("seconds"),
                                    "cpu_seconds": marker.get("cpu_seconds")})
            continue
        say(i, stage.name, ("resuming" if action == "resume" else "running") + f" ({why}) -> {out}")
        # 3. run it: a training stage on every process (data parallel), any other on the main process only
        t0, cpu0 = time.perf_counter(), time.process_time()
        run_stage = _import(stage.run)
        if stage.name in DATA_PARALLEL:
            run_stage(stage_cfg, resume=action == "resume")
        else:
            run_on_main(lambda: run_stage(stage_cfg, resume=action == "resume") and None)
        # wall time, and CPU time of this process (the cost of the stage on a machine that others share)
        seconds, cpu_seconds = time.perf_counter() - t0, time.process_time() - cpu0

        def finish() -> str:
            version = uuid.uuid4().hex
            write_json(out / MARKER, {"stage": stage.name, "status": "done", "inputs": inputs, "version": version,
                                      "seconds": round(seconds, 2), "cpu_seconds": round(cpu_seconds, 2)})
            return version

        versions[stage.name] = run_on_main(finish)
        state["stages"].append({"name": stage.name, "status": "resumed" if action == "resume" else "ran",
                                "seconds": round(seconds, 2), "cpu_seconds": round(cpu_seconds, 2)})
        say(i, stage.name, f"done in {seconds:.1f}s (CPU {cpu_seconds:.1f}s)")
        state["seconds"] = round(time.perf_counter() - t_start, 2)
        if is_main:
            write_json(root / STATE_FILE, state)
        gc.collect()  # models of the finished stage

    # 4. the report, always redrawn from the files (by the main process)
    state["seconds"] = round(time.perf_counter() - t_start, 2)
    t0 = time.perf_counter()
    say(n, "report", "writing")

    def report_() -> str:
        write_json(root / STATE_FILE, state)
        return str(write_report(root))

    report = run_on_main(report_)
    state["stages"].append({"name": "report", "status": "ran", "seconds": round(time.perf_counter() - t0, 2)})
    state["seconds"] = round(time.perf_counter() - t_start, 2)
    state["report"] = str(report)
    if is_main:
        write_json(root / STATE_FILE, state)
    say(n, "report", f"{report}")
    if is_main:
        print(f"pipeline: done in {_fmt_time(state['seconds'])}; report: {report}", file=sys.stderr, flush=True)
    return state
