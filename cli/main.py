"""The `rlhf` command: parse, resolve the config, dispatch. Nothing algorithmic lives here.

Each command names its typed config class and its entry function as "module:attr"
strings, imported only when that command runs, so `rlhf --help` stays instant.

Training commands run unchanged under `accelerate launch ... -m cli.main <command>`; there the main process
alone checks and writes the output directory. `--accelerate_config FILE` does the launch itself: the command
re-runs as `accelerate launch --config_file FILE -m cli.main <command> ...` without that flag
(docs/distributed.md).
"""

from __future__ import annotations

import argparse
import difflib
import importlib
import os
import sys
from dataclasses import dataclass
from typing import Any, Callable

from cli.config import add_config_arguments, resolve_config
from rl_core.infra.config import UserError
from rl_core.infra.runs import StopRequested, config_yaml, end_runs, file_error_line, os_error_line, prepare_output_dir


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
    "tabular": Command("rl_core.control.tabular_config:TabularConfig", "rl_core.control.tabular:run_tabular",
                       "Tabular RL on toy-text envs: policy/value iteration, MC, TD(0), SARSA, Q-learning."),
    "offline": Command("rl_core.control.offline_config:OfflineConfig", "rl_core.control.offline:run_offline",
                       "Offline RL: record Minari data sets from agents; BC, IQL, CQL trained on them."),
    "task": Command("rlhf.tasks.config:TaskConfig", "rlhf.tasks.config:write_task_files",
                    "Write an embedded offline task's data sets and tokenizer (e.g. `rlhf task sentiment`).",
                    positional="name"),
    "pretrain": Command("rlhf.commands.sft:PretrainConfig", "rlhf.commands.sft:train_pretrain",
                        "Build a tiny causal LM from a tokenizer and pretrain it on a text corpus."),
    "sft": Command("rlhf.commands.sft:SFTConfig", "rlhf.commands.sft:train_sft",
                   "Supervised fine-tuning on prompt/completion, text or chat data."),
    "generate": Command("rlhf.commands.generate:GenerateConfig", "rlhf.commands.generate:run_generate",
                        "Sample completions from a model for prompts.", run_dir=False),
    "preferences": Command("rlhf.commands.preferences:PreferencesConfig", "rlhf.commands.preferences:make_preferences",
                           "Sample completions and label preference pairs with simulated annotators."),
    "reward": Command("rlhf.commands.reward:RewardConfig", "rlhf.commands.reward:train_reward",
                      "Train a Bradley-Terry reward model on preference pairs."),
    "score": Command("rlhf.commands.score:ScoreConfig", "rlhf.commands.score:run_score",
                     "Score responses with a reward model.", run_dir=False),
    "dpo": Command("rlhf.commands.dpo:DPOConfig", "rlhf.commands.dpo:train_dpo",
                   "Direct Preference Optimization (sigmoid, IPO, conservative, hinge; reference-free ORPO, SimPO)."),
    "kto": Command("rlhf.commands.kto:KTOConfig", "rlhf.commands.kto:train_kto",
                   "KTO on unpaired desirable/undesirable responses (or pairs, unpaired)."),
    "online_dpo": Command("rlhf.commands.online_dpo:OnlineDPOConfig", "rlhf.commands.online_dpo:train_online_dpo",
                          "Online DPO: pairs sampled from the current policy, labelled by a reward model or function."),
    "ppo": Command("rlhf.commands.ppo:PPOConfig", "rlhf.commands.ppo:train_ppo",
                   "RLHF with PPO (or RLOO, GRPO, REINFORCE) against a reward model or function."),
    "evaluate": Command("rlhf.commands.evaluate:EvaluateConfig", "rlhf.commands.evaluate:run_evaluate",
                        "Evaluate model directories on a prompt set (gold score, reward, KL, diversity)."),
    "report": Command("rlhf.commands.report:ReportConfig", "rlhf.commands.report:run_report",
                      "Write report.md with tables and figures for a pipeline run directory.", run_dir=False,
                      positional="run_dir"),
    "merge": Command("rlhf.commands.merge:MergeConfig", "rlhf.commands.merge:run_merge",
                     "Merge a LoRA adapter into its base model: a plain Hugging Face directory.", run_dir=False,
                     positional="adapter_dir"),
    "pipeline": Command("rlhf.commands.pipeline:PipelineConfig", "rlhf.commands.pipeline:run_pipeline",
                        "The whole story: task, base model, SFT, preferences, reward model, PPO, DPO, report.",
                        resume_any_config=True),
}


# Commands that train on rlhf.engine and so run under `accelerate launch` (one process per device): they take
# --accelerate_config. The others (task, generate, score, evaluate, report, control) run in one process.
DISTRIBUTED = ("pretrain", "sft", "reward", "dpo", "kto", "online_dpo", "ppo", "pipeline")


@dataclass(frozen=True)
class Relaunched:
    """The command ran in child processes under `accelerate launch`; their exit status."""

    returncode: int


def _launched() -> bool:
    """True inside a process that `accelerate launch` (any launcher) or torchrun started."""
    return "ACCELERATE_MIXED_PRECISION" in os.environ or "LOCAL_RANK" in os.environ


def _without_flag(argv: list[str], flag: str) -> list[str]:
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a == flag:
            skip = True
        elif not a.startswith(flag + "="):
            out.append(a)
    return out


def relaunch(config_file: str, argv: list[str]) -> Relaunched:
    """Run ``rlhf <argv>`` again as ``accelerate launch --config_file FILE -m cli.main <argv>`` and wait."""
    import shlex
    import subprocess

    if not os.path.isfile(config_file):
        raise UserError(f"--accelerate_config: no such file {config_file}")
    cmd = [sys.executable, "-m", "accelerate.commands.launch", "--config_file", config_file, "-m", "cli.main", *argv]
    print(f"# rlhf: relaunching under accelerate: accelerate launch {shlex.join(cmd[3:])}", file=sys.stderr, flush=True)
    proc = subprocess.Popen(cmd)
    try:
        return Relaunched(proc.wait())
    except KeyboardInterrupt:
        # Ctrl-C / SIGTERM reached this parent: pass SIGTERM on (torchrun forwards it to the workers, which
        # checkpoint and stop) and wait for them, rather than killing the launcher under them
        import signal

        proc.send_signal(signal.SIGTERM)
        return Relaunched(proc.wait())


def _import(ref: str) -> Any:
    module, attr = ref.split(":")
    return getattr(importlib.import_module(module), attr)


class _Parser(argparse.ArgumentParser):
    """argparse that raises UserError (one line, exit 2) instead of printing usage."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        import re

        # `--lr -3e-4`: a negative number in scientific notation is a value, not an option
        self._negative_number_matcher = re.compile(r"^-(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$")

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
    parser = _Parser(prog=f"rlhf {name}", description=spec.help,
                     )
    g = parser.add_argument_group("run options")
    g.add_argument("--config", metavar="FILE.yaml", help="YAML file of config values (overridden by flags)")
    if spec.run_dir:
        g.add_argument("--overwrite", action="store_true", help="replace an output_dir that already holds a run")
        g.add_argument("--resume", action="store_true", help="continue the run in output_dir from its latest checkpoint")
        g.add_argument("--resume_changed_inputs", "--resume-changed-inputs", action="store_true",
                       help="with --resume: continue although a model or data file changed since the run started")
    g.add_argument("--threads", type=int, default=None, metavar="N",
                   help="torch CPU threads (default: all cores / processes per machine, or $RLHF_THREADS)")
    if name in DISTRIBUTED:
        g.add_argument("--accelerate_config", metavar="FILE.yaml", default=None,
                       help="run under `accelerate launch --config_file FILE` (e.g. configs/accelerate/multi_cpu.yaml; "
                       "see docs/distributed.md); ignored inside a launched process")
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

    # under `accelerate launch` the machine's cores are shared by its processes
    per_machine = int(os.environ.get("LOCAL_WORLD_SIZE", "1") or 1)
    n = n or int(os.environ.get("RLHF_THREADS", "0")) or max(1, (os.cpu_count() or 1) // per_machine)
    torch.set_num_threads(max(1, n))
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:  # already set in this process
        pass


def run_command(name: str, argv: list[str]) -> Any:
    spec = COMMANDS[name]
    cls = _import(spec.config)
    parser = build_parser(name, spec, cls)
    ns, unknown = parser.parse_known_args(argv)
    if unknown:
        raise UserError(f"unknown option '{unknown[0]}'{_closest_flag(parser, unknown[0])}")
    cfg = resolve_config(cls, ns.config, ns)
    if spec.run_dir:
        def prepare() -> None:
            print(f"# rlhf {name}: resolved config\n{config_yaml(cfg)}", file=sys.stderr, flush=True)
            # the pipeline redoes the stages whose inputs changed; every other command refuses to resume on them
            prepare_output_dir(cfg.output_dir, cfg, overwrite=ns.overwrite, resume=ns.resume,
                               check_config=not spec.resume_any_config, inputs={"config": ns.config},
                               record_inputs=not spec.resume_any_config,
                               accept_changed_inputs=ns.resume_changed_inputs)

        if getattr(ns, "accelerate_config", None) and not _launched():
            # refuse a bad config or output_dir here, in one line, before any process starts; the launched
            # processes then run the same command (the directory holds only config.yaml, or the run to resume)
            if not os.path.isfile(ns.accelerate_config):
                raise UserError(f"--accelerate_config: no such file {ns.accelerate_config}")
            prepare()
            return relaunch(ns.accelerate_config, _without_flag([name, *argv], "--accelerate_config"))
        if int(os.environ.get("WORLD_SIZE", "1") or 1) > 1:
            from rlhf.engine import run_on_main  # torch and accelerate load only for the commands that train

            run_on_main(prepare)  # launched: the main process alone checks and writes the output directory
        else:
            prepare()
    set_threads(ns.threads)
    fn: Callable[..., Any] = _import(spec.run)
    result = fn(cfg, resume=ns.resume) if spec.run_dir else fn(cfg)
    if int(os.environ.get("WORLD_SIZE", "1") or 1) > 1:
        from rlhf.engine import end_processes  # (as above: only launched training runs get here)

        end_processes()
    return result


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
    previous_handlers = _terminate_as_interrupt()
    ok = False
    try:
        if name not in COMMANDS:
            close = difflib.get_close_matches(name, list(COMMANDS), n=1)
            hint = f"; did you mean '{close[0]}'?" if close else f"; commands: {', '.join(COMMANDS)}"
            raise UserError(f"unknown command '{name}'{hint}")
        result = run_command(name, argv[1:])
        code = result.returncode if isinstance(result, Relaunched) else 0
        ok = code == 0
        return code
    except UserError as e:
        if debug:
            raise
        _close_progress_bars()
        print(error_line(f"{e}{end_runs(False)}"), file=sys.stderr)
        return 2
    except KeyboardInterrupt as e:
        # rl_core.infra.runs.StopRequested: a run stopped by SIGINT/SIGTERM (after its checkpoint), 128 + signal
        _close_progress_bars()
        print(f"interrupted: {e}" if str(e) else "interrupted", file=sys.stderr)
        return getattr(e, "exit_code", 130)
    except OSError as e:
        # permission, full disk, read-only or network file system...: the file and the reason, in one line
        if debug:
            raise
        _close_progress_bars()
        print(error_line(os_error_line(e) + end_runs(False)), file=sys.stderr)
        return 2
    except Exception as e:
        # a damaged safetensors file, or a full disk under safetensors or torch.save, that no caller named
        line = file_error_line(e)
        if debug or line is None:
            raise
        _close_progress_bars()
        print(error_line(line + end_runs(False)), file=sys.stderr)
        return 2
    finally:
        # an --overwrite's old run is deleted if this run went well, put back if it failed before it started;
        # the output-directory locks are released
        end_runs(ok)
        _restore_handlers(previous_handlers)


def error_line(e: BaseException | str) -> str:
    """``error: <message>`` on one line, whatever the message quotes (a value or key holding a newline)."""
    return "error: " + str(e).replace("\r", "\\r").replace("\n", "\\n")


def _close_progress_bars() -> None:
    """Close the progress bars a failed run left open, so that the error is the last line on stderr."""
    tqdm = sys.modules.get("tqdm.std")
    for bar in list(getattr(getattr(tqdm, "tqdm", None), "_instances", ())):
        bar.close()


def _terminate_as_interrupt() -> dict[int, Any]:
    """SIGTERM raises StopRequested (exit 143, a one-line message) where it would kill the process silently;
    training loops install their own handlers that first checkpoint. Returns the handlers to restore."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return {}
    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}

    def terminated(signum: int, frame: Any) -> None:
        raise StopRequested(f"stopped by {signal.Signals(signum).name}", signum)

    if previous[signal.SIGTERM] == signal.SIG_DFL:
        signal.signal(signal.SIGTERM, terminated)
    return previous


def _restore_handlers(previous: dict[int, Any]) -> None:
    import signal

    for s, h in previous.items():
        if h is not None:
            signal.signal(s, h)


if __name__ == "__main__":
    sys.exit(main())
