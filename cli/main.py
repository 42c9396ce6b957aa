"""The `rlhf` command: parse, resolve the config, dispatch. Nothing algorithmic lives here.

Each command names its typed config class and its entry function as "module:attr"
strings, imported only when that command runs, so `rlhf --help` stays instant.
"""

from __future__ import annotations

import argparse
import difflib
import importlib
import os
import sys
from dataclasses import dataclass
from typing import Any, Callable

from rl_core.config import UserError


@dataclass(frozen=True)
class Command:
    config: str  # "module:ConfigClass"
    run: str  # "module:function"; called as run(cfg) or run(cfg, resume=...) when run_dir
    help: str
    run_dir: bool = True  # has an output_dir that holds a run (refuse/overwrite/resume, config.yaml)
    positional: str | None = None  # a config field also accepted as the first positional argument
    resume_any_config: bool = False  # --resume accepts a changed config (the command redoes what changed)


COMMANDS: dict[str, Command] = {
    "control": Command("rl_core.control.config:ControlConfig", "rl_core.control.train:train_control",
                       "Train an RL agent (REINFORCE, A2C, PPO) on a Gymnasium control environment."),
    "task": Command("rlhf.tasks.config:TaskConfig", "rlhf.tasks.config:write_task_files",
                    "Write an embedded offline task's data sets and tokenizer (e.g. `rlhf task sentiment`).",
                    positional="name"),
    "pretrain": Command("rlhf.sft:PretrainConfig", "rlhf.sft:train_pretrain",
                        "Build a tiny causal LM from a tokenizer and pretrain it on a text corpus."),
    "sft": Command("rlhf.sft:SFTConfig", "rlhf.sft:train_sft",
                   "Supervised fine-tuning on prompt/completion, text or chat data."),
    "generate": Command("rlhf.generate:GenerateConfig", "rlhf.generate:run_generate",
                        "Sample completions from a model for prompts.", run_dir=False),
    "preferences": Command("rlhf.preferences:PreferencesConfig", "rlhf.preferences:make_preferences",
                           "Sample completions and label preference pairs with simulated annotators."),
    "reward": Command("rlhf.reward:RewardConfig", "rlhf.reward:train_reward",
                      "Train a Bradley-Terry reward model on preference pairs."),
    "score": Command("rlhf.score:ScoreConfig", "rlhf.score:run_score",
                     "Score responses with a reward model.", run_dir=False),
    "dpo": Command("rlhf.dpo:DPOConfig", "rlhf.dpo:train_dpo",
                   "Direct Preference Optimization (sigmoid, IPO, conservative, hinge)."),
    "ppo": Command("rlhf.ppo:PPOConfig", "rlhf.ppo:train_ppo",
                   "RLHF with PPO (or RLOO, GRPO, REINFORCE) against a reward model or function."),
    "evaluate": Command("rlhf.evaluate:EvaluateConfig", "rlhf.evaluate:run_evaluate",
                        "Evaluate model directories on a prompt set (gold score, reward, KL, diversity)."),
    "report": Command("rlhf.report:ReportConfig", "rlhf.report:run_report",
                      "Write report.md with tables and figures for a pipeline run directory.", run_dir=False,
                      positional="run_dir"),
    "pipeline": Command("rlhf.pipeline:PipelineConfig", "rlhf.pipeline:run_pipeline",
                        "The whole story: task, base model, SFT, preferences, reward model, PPO, DPO, report.",
                        resume_any_config=True),
}


def _import(ref: str) -> Any:
    module, attr = ref.split(":")
    return getattr(importlib.import_module(module), attr)


class _Parser(argparse.ArgumentParser):
    """argparse that raises UserError (one line, exit 2) instead of printing usage."""

    def error(self, message: str) -> None:  # type: ignore[override]
        raise UserError(f"{self.prog}: {message}")


def _usage() -> str:
    width = max(map(len, COMMANDS))
    lines = ["usage: rlhf <command> [--config FILE.yaml] [--key value ...]", "",
             "Preference fine-tuning of language models on one shared RL core.", "", "commands:"]
    lines += [f"  {name:<{width}}  {c.help}" for name, c in COMMANDS.items()]
    lines += ["", "`rlhf <command> --help` lists every config field with its default.",
              "Precedence: defaults < --config YAML < command-line flags."]
    return "\n".join(lines)


def build_parser(name: str, spec: Command, cls: type) -> argparse.ArgumentParser:
    from cli.config import add_config_arguments

    parser = _Parser(prog=f"rlhf {name}", description=spec.help,
                     )
    g = parser.add_argument_group("run options")
    g.add_argument("--config", metavar="FILE.yaml", help="YAML file of config values (overridden by flags)")
    if spec.run_dir:
        g.add_argument("--overwrite", action="store_true", help="replace an output_dir that already holds a run")
        g.add_argument("--resume", action="store_true", help="continue the run in output_dir from its latest checkpoint")
    g.add_argument("--threads", type=int, default=None, metavar="N",
                   help="torch CPU threads (default: all cores, or $RLHF_THREADS)")
    g.add_argument("--debug", action="store_true", help="show tracebacks for errors")
    if spec.positional:
        parser.add_argument(f"cfg::{spec.positional}", nargs="?", default=argparse.SUPPRESS, metavar=spec.positional.upper(),
                            help=f"same as --{spec.positional}")
    add_config_arguments(parser.add_argument_group("config"), cls)  # type: ignore[arg-type]
    return parser


def _closest_flag(parser: argparse.ArgumentParser, unknown: str) -> str:
    flags = [s for a in parser._actions for s in a.option_strings]
    close = difflib.get_close_matches(unknown.split("=")[0], flags, n=1, cutoff=0.5)
    return f"; did you mean '{close[0]}'?" if close else ""


def set_threads(n: int | None) -> None:
    """Set torch's intra-op thread count deliberately (default: every core).

    Tiny models gain nothing from oversubscription; inter-op threads stay at 1.
    """
    import torch

    n = n or int(os.environ.get("RLHF_THREADS", "0")) or (os.cpu_count() or 1)
    torch.set_num_threads(max(1, n))
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:  # already set in this process
        pass


def run_command(name: str, argv: list[str]) -> Any:
    from cli.config import resolve_config

    spec = COMMANDS[name]
    cls = _import(spec.config)
    parser = build_parser(name, spec, cls)
    ns, unknown = parser.parse_known_args(argv)
    if unknown:
        raise UserError(f"unknown option '{unknown[0]}'{_closest_flag(parser, unknown[0])}")
    cfg = resolve_config(cls, ns.config, ns)
    if spec.run_dir:
        from rl_core.runs import config_yaml, prepare_output_dir

        print(f"# rlhf {name}: resolved config\n{config_yaml(cfg)}", file=sys.stderr, flush=True)
        prepare_output_dir(cfg.output_dir, cfg, overwrite=ns.overwrite, resume=ns.resume,
                           check_config=not spec.resume_any_config)
    set_threads(ns.threads)
    fn: Callable[..., Any] = _import(spec.run)
    return fn(cfg, resume=ns.resume) if spec.run_dir else fn(cfg)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    if argv[0] == "--version":
        from importlib.metadata import version

        print(f"rlhf {version('rlhf')}")
        return 0
    name = argv[0]
    try:
        if name not in COMMANDS:
            close = difflib.get_close_matches(name, list(COMMANDS), n=1)
            hint = f"; did you mean '{close[0]}'?" if close else f"; commands: {', '.join(COMMANDS)}"
            raise UserError(f"unknown command '{name}'{hint}")
        run_command(name, argv[1:])
        return 0
    except UserError as e:
        if debug:
            raise
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
