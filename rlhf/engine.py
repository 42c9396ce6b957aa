"""The one training engine every language-model stage (SFT, pretraining, reward, DPO, PPO) runs on.

It is plumbing on top of ``accelerate``: seeding, AdamW + a ``transformers`` scheduler, gradient
accumulation and clipping, fp32/bf16, a progress bar, metrics (``metrics.jsonl`` + accelerate trackers),
periodic evaluation, atomic checkpoints, ``--resume``, a non-finite guard, the final Hugging Face save and
``summary.json``. There is no trainer class to subclass: a stage builds a :class:`Run` with
:func:`start_run` and writes its own loop, top to bottom, calling the run's small methods.

Usage (the whole SFT loop; :mod:`rlhf.commands.sft` is the worked example)::

    run = start_run(cfg, stage="sft", resume=resume)                 # accelerator, seed, logger
    train_dl = run.dataloader(train_set, collate, shuffle=True)
    # AdamW, accelerate's prepare, the schedule over max_steps or num_epochs, then --resume's restore
    model, optimizer, train_dl, eval_dl, scheduler = run.setup_training(model, train_dl, eval_dl)
    for micro_batches in run.train_steps(train_dl):                  # one optimizer step per item
        stats = run.accumulate(model, micro_batches, loss_fn)        # loss_fn(batch) -> (loss, stats)
        stats |= run.optimizer_step(model, optimizer, scheduler)     # clip, non-finite guard, step
        run.track(stats)                                             # window means every log_every steps
        if run.due(cfg.eval_every): run.log(run.evaluate(model, eval_dl, eval_fn))
        if run.due(cfg.save_every): run.save_checkpoint()
    run.save_checkpoint()
    run.finish(model, tokenizer, summary={...})                      # HF dir + summary.json

Contracts:

- ``cfg.batch_size`` is per process and per micro-batch; one optimizer step sees
  ``batch_size * grad_accum_steps * num_processes`` examples. ``run.step`` counts optimizer steps
  (skipped non-finite steps included: their data was consumed).
- Gradient accumulation groups micro-batches explicitly (``train_steps`` yields the group) and scales each
  micro-batch loss by ``1/len(group)``, so the short last group of an epoch is averaged correctly;
  ``accelerator.no_sync`` skips the gradient all-reduce on all but the last micro-batch.
- ``loss_fn(batch) -> (loss, stats)``: ``loss`` a scalar tensor; ``stats`` detached floats with full metric
  names (``"train/accuracy"``); they are averaged over micro-batches, steps of the logging window and
  processes. The key ``"train/num_tokens"`` is summed instead and gives ``train/tokens_per_second``.
- ``eval_fn(model, batch) -> dict of per-example tensors [B]`` (e.g. summed NLL and token counts);
  :meth:`Run.evaluate` sums them over the whole eval set across processes (``gather_for_metrics`` drops
  the padding duplicates) and returns the totals; the stage turns totals into metrics.
- Only the main process writes files; every process must call every method (they contain collectives).
- Data parallel (``accelerate launch``, docs/distributed.md): the prepared loaders shard each batch list
  (batch ``j`` to process ``j % num_processes``), DDP averages gradients, ``accumulate(count_fn=...)``
  makes per-token losses exact under any split, :meth:`Run.map_sharded` splits a no-grad pass over a data
  set, and :meth:`Run.restore` resumes on another process count where the data position carries over
  (:func:`resume_position`; otherwise a one-line UserError).
- Checkpoints live in ``output_dir/checkpoints/step-NNNNNNN`` (``accelerator.save_state`` plus
  ``trainer_state.json``), are written to a temporary directory, sealed with ``manifest.json`` (size and
  checksum of every file, written last) and renamed, and only the last ``keep_checkpoints`` are kept.
  ``--resume`` takes the newest one that matches its manifest (a damaged one is reported in one line and
  passed over); ``restore`` loads it and cuts ``metrics.jsonl`` back to the rows written before it.
- SIGINT/SIGTERM set a flag; at the next step boundary the run saves a checkpoint and raises
  :class:`rl_core.infra.runs.StopRequested` (the CLI exits 130/143). docs/reliability.md has the whole story.
- Data order is a function of ``(seed, epoch)`` only (:class:`EpochSampler`), so a resumed run skips the
  consumed batches of the current epoch and then sees exactly the batches the uninterrupted run saw.
"""

from __future__ import annotations

import ast
import datetime
import json
import logging
import math
import os
import shutil
import sys
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import torch

from rl_core.infra.checkpoint import (
    CHECKPOINT_DIR,
    begin_checkpoint,
    discard_partial,
    io_errors,
    io_reason,
    prune_checkpoints,
    seal_checkpoint,
    step_dir,
    usable_checkpoint,
    write_failure,
)
from rl_core.infra.checkpoint import latest_checkpoint as _latest_in
from rl_core.infra.config import UserError, check, check_positive, check_range, option
from rl_core.infra.guard import MAX_CONSECUTIVE_NONFINITE, NonFiniteError, NonFiniteGuard, check_finite_parameters
from rl_core.infra.runs import (
    SUMMARY_FILE,
    MetricsLogger,
    StopRequested,
    StopSignals,
    discard_partial_writes,
    write_json,
)
from rlhf.adapters import PeftConfig, parameter_report
from rlhf.fast_forward import set_fast_forward
from rlhf import models

LengthOrder = Literal["transformers", "shuffled_batches"]  # EpochSampler's length-grouped orders
TRAINER_STATE = "trainer_state.json"
TOKENS_KEY = "train/num_tokens"
PROCESS_GROUP_TIMEOUT = datetime.timedelta(hours=3)  # see run_on_main
MAX_FLOAT32 = 3.4028234663852886e38
__all__ = ["TrainConfig", "EpochSampler", "Run", "start_run", "run_on_main", "end_processes", "resume_position",
           "data_metrics",
           "latest_checkpoint", "NonFiniteError", "MAX_CONSECUTIVE_NONFINITE", "TOKENS_KEY", "CHECKPOINT_DIR"]


class TiedAliasNotice(logging.Filter):
    """Drops accelerate's "Removed shared tensor {...} while saving" warning (printed at every checkpoint of a
    model whose LM head is tied to its embeddings) when every name it lists is a tied alias in ``models``: a
    later name of a group of state-dict entries sharing one storage, which safetensors stores once, as
    accelerate drops it. ``--resume`` loads a checkpoint into a model built with the same ties, which restore
    the alias, so the warning says nothing to act on; a shared tensor that is not such an alias keeps it."""

    _PREFIX = "Removed shared tensor "

    def __init__(self, models: Iterable[torch.nn.Module]):
        super().__init__()
        self.aliases: set[str] = set()
        try:
            for model in models:
                seen: set[tuple[int, int]] = set()
                for name, tensor in model.state_dict().items():
                    if not isinstance(tensor, torch.Tensor):
                        continue
                    key = (tensor.untyped_storage().data_ptr(), tensor.untyped_storage().nbytes())
                    if key in seen:  # accelerate's names: the module's own, or under a DDP wrapper's "module."
                        self.aliases.update((name, "module." + name))
                    seen.add(key)
        except (RuntimeError, NotImplementedError, TypeError):  # a sharded state dict: the warning stays
            self.aliases.clear()

    def filter(self, record: logging.LogRecord) -> bool:
        msg = record.getMessage()
        start, end = msg.find(self._PREFIX), msg.find(" while saving")
        if start < 0 or end < start:
            return True
        try:
            names = ast.literal_eval(msg[start + len(self._PREFIX): end])
        except (ValueError, SyntaxError):
            return True
        return not (isinstance(names, set) and names and names <= self.aliases)


# ----------------------------------------------------------------------------- the common config
@dataclass
class TrainConfig:
    """Fields every training stage has; stage configs subclass this and add their own."""

    output_dir: str = option("runs/train", "directory for checkpoints, metrics, the final model and summary.json")
    seed: int = option(0, "seed for weights, data order and sampling")
    lr: float = option(1e-3, "peak learning rate (AdamW)")
    weight_decay: float = option(0.0, "AdamW weight decay (not applied to biases and norm weights)")
    batch_size: int = option(32, "examples per micro-batch per process")
    grad_accum_steps: int = option(1, "micro-batches per optimizer step")
    max_steps: int = option(0, "optimizer steps to train; 0 = num_epochs passes over the data")
    num_epochs: int = option(1, "passes over the training data (when max_steps is 0)")
    lr_scheduler: str = option("cosine", "transformers.get_scheduler name: linear, cosine, constant, "
                               "constant_with_warmup, ...")
    warmup_ratio: float = option(0.0, "fraction of the steps spent warming the learning rate up from 0")
    max_grad_norm: float = option(1.0, "clip the gradient norm to this; 0 = no clipping")
    precision: Literal["fp32", "bf16"] = option("fp32", "fp32, or bf16 autocast (trained weights stay fp32; a LoRA "
                                                 "model's frozen base is kept in bf16: peft.base_dtype)")
    eval_every: int = option(0, "evaluate every N steps (0 = only at the start and end)")
    save_every: int = option(0, "checkpoint every N steps (0 = only at the end)")
    log_every: int = option(10, "log training metrics every N steps")
    keep_checkpoints: int = option(2, "how many of the latest checkpoints to keep")
    tensorboard: bool = option(True, "also log to TensorBoard (output_dir/tensorboard) when it is installed")
    skip_invalid: bool = option(False, "drop invalid data rows (and count them) instead of stopping")
    group_by_length: bool = option(False, "batch examples of similar length together (less padding compute; "
                                   "the order stays a function of seed and epoch)")
    on_nonfinite: Literal["skip", "stop"] = option("skip", "on a NaN/inf loss or gradient: skip the update, "
                                                   "or stop with an error")
    peft: PeftConfig = option(PeftConfig(), "LoRA: train a low-rank adapter instead of every weight "
                              "(--peft.enabled true --peft.r 16); the reference is the model with it disabled")
    gradient_checkpointing: bool = option(False, "recompute activations in the backward pass instead of storing "
                                          "them (less memory, more compute)")
    fast_forward: Literal["auto", "off"] = option("auto", "auto: Llama/Mistral/Qwen2 models run a lean forward of "
                                                  "their own weights (same numbers, less overhead); off: always "
                                                  "the Hugging Face forward")
    compile: bool = option(False, "torch.compile the trained model's decoder layers (accelerate's regional "
                           "compilation, inductor, dynamic shapes): the first step compiles (36 s on 2 cores "
                           "for a 135M LoRA model), later ones run fused kernels (there about 1.1x); pays only on "
                           "long runs. The model then runs transformers' forward, compiled, not the lean one; "
                           "a graph torch cannot compile runs uncompiled")
    release_memory: bool = option(False, "give freed tensor memory back to the OS at once (Linux glibc: a fixed "
                                  "128 KiB mmap threshold): lower peak RSS (135M-shape LoRA DPO: -0.4 GiB) but "
                                  "slower steps (page faults; ~1.6x with 2 threads); false: glibc's default")

    def __post_init__(self) -> None:
        check(bool(str(self.output_dir).strip()), "output_dir must not be empty")
        check(self.lr > 0, f"lr must be > 0, got {self.lr!r}")
        # (an lr beyond float32's range makes the optimiser step itself fail)
        check(self.lr <= MAX_FLOAT32, f"lr must be a finite number <= {MAX_FLOAT32:.3g}, got {self.lr!r}")
        check_positive(self, "batch_size", "grad_accum_steps", "num_epochs", "log_every", "keep_checkpoints")
        check_positive(self, "weight_decay", "max_steps", "max_grad_norm", "eval_every", "save_every", allow_zero=True)
        check_range(self, "warmup_ratio", 0.0, 1.0)
        from transformers.trainer_utils import SchedulerType

        names = [s.value for s in SchedulerType]
        if self.lr_scheduler not in names:
            import difflib

            close = difflib.get_close_matches(self.lr_scheduler, names, n=1)
            check(False, f"lr_scheduler: unknown scheduler {self.lr_scheduler!r}"
                  + (f" (did you mean {close[0]!r}?)" if close else f"; choose from {', '.join(names)}"))


# ----------------------------------------------------------------------------- data order
class EpochSampler(torch.utils.data.Sampler[int]):
    """A shuffling sampler whose order depends only on ``(seed, epoch)``.

    Every process draws the same permutation (accelerate then shards it), and a resumed run can skip
    the batches of the current epoch it already consumed: nothing depends on how much global RNG was
    used before.

    With ``lengths`` and ``batch_size`` (``group_by_length``) a batch holds examples of similar length, so
    little compute goes to padding. ``length_order`` picks how:

    - ``"transformers"``: transformers' ``get_length_grouped_indices``: the permutation is cut into
      megabatches of up to 50 batches, each sorted by decreasing length (SFT, DPO).
    - ``"shuffled_batches"``: the permutation is cut into megabatches of ``mega_batch_mult`` batches, each
      sorted by decreasing length and cut into batches; the full batches are then shuffled and the one
      partial batch (if any) goes last, so the DataLoader's consecutive ``batch_size`` chunks are exactly
      these batches (reward). Smaller megabatches keep batches more mixed in content. Naive form::

          perm = shuffle(range(n)); batches = []
          for mega in chunks(perm, mega_batch_mult * batch_size):
              batches += chunks(sorted(mega, key=length, reverse=True), batch_size)
          order = shuffle(full batches) + partial batch
    """

    def __init__(self, n: int, seed: int, shuffle: bool = True, lengths: Sequence[int] | None = None,
                 batch_size: int | None = None, length_order: LengthOrder = "transformers",
                 mega_batch_mult: int = 8):
        self.n, self.seed, self.shuffle, self.epoch = n, seed, shuffle, 0
        if lengths is not None and len(lengths) != n:
            raise ValueError(f"lengths has {len(lengths)} entries for {n} examples")
        if length_order not in ("transformers", "shuffled_batches"):
            raise ValueError(f"length_order must be 'transformers' or 'shuffled_batches', got {length_order!r}")
        if mega_batch_mult < 1:
            raise ValueError(f"mega_batch_mult must be >= 1, got {mega_batch_mult}")
        self.lengths, self.batch_size = lengths, batch_size
        self.length_order, self.mega_batch_mult = length_order, mega_batch_mult

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return self.n

    def __iter__(self) -> Iterator[int]:
        if not self.shuffle:
            return iter(range(self.n))
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + self.epoch)
        if self.lengths is None or not self.batch_size:
            return iter(torch.randperm(self.n, generator=g).tolist())
        if self.length_order == "transformers":
            from transformers.trainer_pt_utils import get_length_grouped_indices

            return iter(get_length_grouped_indices(list(self.lengths), self.batch_size, generator=g))
        lengths, bs = self.lengths, self.batch_size
        perm = torch.randperm(self.n, generator=g).tolist()
        mega = bs * self.mega_batch_mult
        batches: list[list[int]] = []
        for i in range(0, self.n, mega):
            chunk = sorted(perm[i:i + mega], key=lambda j: -lengths[j])
            batches += [chunk[k:k + bs] for k in range(0, len(chunk), bs)]
        partial = [b for b in batches if len(b) < bs]
        full = [b for b in batches if len(b) == bs]
        order = torch.randperm(len(full), generator=g).tolist()
        return iter([j for b in [full[o] for o in order] + partial for j in b])


# ----------------------------------------------------------------------------- the run context
@dataclass
class Progress:
    """The checkpoint state of a run: where it stands (optimizer steps, epoch, the data position in it) and what
    the stage keeps across a resume (``extra_state``). Everything here goes into ``trainer_state.json``."""

    step: int = 0  # optimizer steps done (skipped non-finite steps included: their data was consumed)
    total_steps: int = 0
    epoch: int = 0
    batch_in_epoch: int = 0  # micro-batches of the current epoch consumed, per process
    epoch_batches: int = 0  # micro-batches per epoch of the prepared training loader, per process
    extra_state: dict[str, Any] = field(default_factory=dict)


class MetricsState:
    """The metrics state of a run: ``metrics.jsonl``, the open logging window (means every ``log_every``
    steps) and the throughput clocks. A checkpoint carries :meth:`state_dict` (the window and the rows written),
    so a resumed run logs exactly what the uninterrupted one logged; the clocks measure this process only."""

    def __init__(self, logger: MetricsLogger):
        self.logger = logger
        self.window: dict[str, list[float]] = {}
        self.window_tokens = 0.0
        self.window_start = 0.0  # value of train_time when the logging window opened
        self.total_tokens = 0.0
        self.train_time = 0.0  # forward/backward/optimizer step
        self.loop_time = 0.0  # wall time of the training loop (data, steps, logging, periodic eval/saves)
        self.last_train_metrics: dict[str, float] = {}

    def add(self, stats: dict[str, float]) -> None:
        """One step's stats into the window (``train/num_tokens`` is summed, the others averaged later)."""
        for k, v in stats.items():
            if k == TOKENS_KEY:
                self.window_tokens += float(v)
            else:
                self.window.setdefault(k, []).append(float(v))

    def window_means(self) -> tuple[list[str], list[float]]:
        """``(keys, local means)`` of the open window, keys sorted."""
        keys = sorted(self.window)
        return keys, [sum(self.window[k]) / len(self.window[k]) for k in keys]

    def close_window(self) -> None:
        self.window, self.window_tokens, self.window_start = {}, 0.0, self.train_time

    def state_dict(self) -> dict[str, Any]:
        return {"window": self.window, "window_tokens": self.window_tokens, "metrics_rows": self.logger.rows}

    def load_state_dict(self, st: dict[str, Any]) -> None:
        self.window = {k: list(v) for k, v in st.get("window", {}).items()}
        self.window_tokens = float(st.get("window_tokens", 0.0))


class Run:
    """One training run: the accelerator, the output directory, and two kinds of state kept apart --
    :class:`Progress` (``run.progress``: what a checkpoint restores) and :class:`MetricsState` (``run.metrics``:
    metrics.jsonl, the logging window, throughput) -- plus the non-finite guard (``run.guard``).

    Build it with :func:`start_run`. Attributes: ``cfg``, ``accelerator``, ``out`` (Path), ``is_main``,
    ``step``, ``total_steps``, ``epoch``, ``batch_in_epoch``, ``extra_state`` (a dict the stage may fill; saved
    in checkpoints and restored) -- the fields of :class:`Progress` --, ``resumed_from`` (checkpoint Path or
    None), ``skipped_steps``, ``last_train_metrics``.
    """

    def __init__(self, cfg: TrainConfig, stage: str, accelerator: Any, resume_dir: Path | None,
                 resume_state: dict[str, Any] | None):
        self.cfg, self.stage, self.accelerator = cfg, stage, accelerator
        self.out = Path(cfg.output_dir)
        self.is_main: bool = accelerator.is_main_process
        self.progress = Progress(total_steps=cfg.max_steps)
        self.resumed_from: Path | None = None
        self._resume_dir, self._resume_state = resume_dir, resume_state
        # one optimizer step's NaN/inf loss or gradient: skipped or stopped (rl_core.infra.guard)
        self.guard = NonFiniteGuard(stage, cfg.on_nonfinite, warn=self.print)
        self._nonfinite_loss = False
        self._t0 = time.perf_counter()
        self._saved_step: int | None = None
        self.metrics = MetricsState(MetricsLogger(
            self.out, tensorboard=False, enabled=self.is_main,
            truncate_after_step=None if resume_state is None else int(resume_state["step"]),
            keep_rows=None if resume_state is None else resume_state.get("metrics_rows")))
        # SIGINT/SIGTERM: finish the step, checkpoint, stop (StopRequested; the CLI exits 130/143)
        self._signals = StopSignals(stage).install()
        self._bar = None
        self._models: list[torch.nn.Module] = []  # prepared models: checked for NaN/inf before each save

    # ------------------------------------------------------------------ the progress, as attributes
    step = property(lambda self: self.progress.step, lambda self, v: setattr(self.progress, "step", v))
    total_steps = property(lambda self: self.progress.total_steps,
                           lambda self, v: setattr(self.progress, "total_steps", v))
    epoch = property(lambda self: self.progress.epoch, lambda self, v: setattr(self.progress, "epoch", v))
    batch_in_epoch = property(lambda self: self.progress.batch_in_epoch,
                              lambda self, v: setattr(self.progress, "batch_in_epoch", v))
    extra_state = property(lambda self: self.progress.extra_state,
                           lambda self, v: setattr(self.progress, "extra_state", v))

    @property
    def last_train_metrics(self) -> dict[str, float]:
        """The means of the last logged training window."""
        return self.metrics.last_train_metrics

    @property
    def logger(self) -> MetricsLogger:
        return self.metrics.logger

    @property
    def skipped_steps(self) -> int:
        """Optimizer steps skipped by the non-finite guard (their data counts as consumed)."""
        return self.guard.skipped

    @skipped_steps.setter
    def skipped_steps(self, n: int) -> None:
        self.guard.skipped = n

    def latest_checkpoint(self) -> Path | None:
        """This run's newest checkpoint directory (None before the first)."""
        return _latest_in(self.out / CHECKPOINT_DIR, TRAINER_STATE)

    # ------------------------------------------------------------------ building blocks
    def dataloader(self, dataset: Sequence[Any], collate_fn: Callable[[list[Any]], Any], *,
                   batch_size: int | None = None, shuffle: bool = False,
                   lengths: Sequence[int] | None = None,
                   length_order: LengthOrder = "transformers") -> torch.utils.data.DataLoader:
        """A (not yet prepared) DataLoader; shuffled by :class:`EpochSampler` when ``shuffle``, and grouped
        by length (in ``length_order``, see :class:`EpochSampler`) when ``cfg.group_by_length`` and the
        examples' ``lengths`` are given. ``loader.sampler`` is the :class:`EpochSampler`."""
        bs = batch_size or self.cfg.batch_size
        grouped = shuffle and lengths is not None and self.cfg.group_by_length
        sampler = EpochSampler(len(dataset), self.cfg.seed, shuffle=shuffle, lengths=lengths if grouped else None,
                               batch_size=bs if grouped else None, length_order=length_order)
        return torch.utils.data.DataLoader(dataset, batch_size=bs, sampler=sampler, collate_fn=collate_fn,
                                           num_workers=0)

    def optimizer(self, model: torch.nn.Module, *, lr: float | None = None,
                  weight_decay: float | None = None) -> torch.optim.Optimizer:
        """AdamW; biases and 1-d weights (norms) get no weight decay (the usual GPT recipe)."""
        wd = self.cfg.weight_decay if weight_decay is None else weight_decay
        params = {id(p): (n, p) for n, p in model.named_parameters() if p.requires_grad}.values()
        decay = [p for n, p in params if p.ndim >= 2]
        no_decay = [p for n, p in params if p.ndim < 2]
        groups = [{"params": decay, "weight_decay": wd}, {"params": no_decay, "weight_decay": 0.0}]
        # The fused kernel (one pass per parameter instead of ~10 ops each: 6.1 -> 1.9 ms a step for a 1.1M
        # Llama on one CPU core) wherever torch has it; FSDP's sharded parameters keep the default.
        from accelerate.utils import DistributedType

        fused = (self.accelerator.device.type in ("cpu", "cuda")
                 and self.accelerator.distributed_type != DistributedType.FSDP)
        return torch.optim.AdamW([g for g in groups if g["params"]], lr=lr or self.cfg.lr, fused=fused or None)

    def prepare(self, *objects: Any) -> Any:
        """``accelerator.prepare`` (device placement, DDP wrapping, data sharding)."""
        self._models += [o for o in objects if isinstance(o, torch.nn.Module)]
        return self.accelerator.prepare(*objects)

    def plan_steps(self, train_dl: Any) -> int:
        """Set and return ``total_steps``: ``max_steps``, or ``num_epochs`` passes over the prepared loader."""
        n = self.progress.epoch_batches = len(train_dl)
        if n == 0:
            raise UserError(f"{self.stage}: the training set yields no batches")
        per_epoch = math.ceil(n / self.cfg.grad_accum_steps)
        self.total_steps = self.cfg.max_steps or per_epoch * self.cfg.num_epochs
        return self.total_steps

    def scheduler(self, optimizer: torch.optim.Optimizer, total_steps: int | None = None) -> Any:
        """``transformers.get_scheduler(cfg.lr_scheduler)`` over ``total_steps`` with ``warmup_ratio`` warm-up.

        Not passed through ``accelerator.prepare`` (which would step it once per process); it is stepped
        once per applied optimizer step and registered so checkpoints carry it.
        """
        from transformers import get_scheduler

        total = total_steps or self.total_steps
        if not total:
            raise ValueError("scheduler: call plan_steps() first or pass total_steps")
        sched = get_scheduler(self.cfg.lr_scheduler, optimizer, num_warmup_steps=math.ceil(self.cfg.warmup_ratio * total),
                              num_training_steps=total)
        self.accelerator.register_for_checkpointing(sched)
        return sched

    def setup_training(self, model: torch.nn.Module, train_dl: Any, eval_dl: Any = None
                       ) -> tuple[torch.nn.Module, torch.optim.Optimizer, Any, Any, Any]:
        """The set-up every stage does between building its data and its loop, in this order: AdamW
        (:meth:`optimizer`), ``accelerate`` preparation of model, optimiser and training loader (then of
        ``eval_dl``, when given), the schedule over :meth:`plan_steps` (``max_steps`` or ``num_epochs``),
        and, with ``--resume``, :meth:`restore` (weights, optimiser, scheduler, RNG, data position).

        Returns ``(model, optimizer, train_dl, eval_dl, scheduler)``, prepared (``eval_dl`` stays None when
        not given); ``run.total_steps`` and ``run.step`` are set.
        """
        self.print(parameter_report(model, self.stage))  # trainable / total parameters and the weights' memory
        optimizer = self.optimizer(model)
        model, optimizer, train_dl = self.prepare(model, optimizer, train_dl)
        if eval_dl is not None:
            eval_dl = self.prepare(eval_dl)
        scheduler = self.scheduler(optimizer, self.plan_steps(train_dl))
        self.restore()
        return model, optimizer, train_dl, eval_dl, scheduler

    # ------------------------------------------------------------------ resume
    def restore(self) -> bool:
        """Load the latest checkpoint when resuming (after ``prepare`` and ``scheduler``); True if one was loaded.

        Restores weights, optimiser, scheduler, RNG states, the step counter, the data position and
        ``extra_state``. A fresh run (or ``--resume`` with no checkpoint yet) starts at step 0.
        """
        if self._resume_dir is None:
            return False
        st = self._resume_state or {}
        acc = self.accelerator
        saved_n = int(st.get("num_processes", acc.num_processes))
        # checked before load_state, so a refused resume changes nothing
        self.epoch, self.batch_in_epoch = resume_position(
            int(st.get("epoch", 0)), int(st.get("batch_in_epoch", 0)), int(st.get("epoch_batches", 0)),
            saved_n, acc.num_processes, max_steps=self.cfg.max_steps,
            saved_type=str(st.get("distributed_type", acc.distributed_type)), now_type=str(acc.distributed_type))
        acc.load_state(str(self._resume_dir))
        self.step = int(st["step"])
        if saved_n != acc.num_processes:
            self.print(f"resuming a checkpoint of {saved_n} process(es) on {acc.num_processes}: the global batch "
                       f"changes from {saved_n} to {acc.num_processes} x the per-process batch")
        self.skipped_steps = int(st.get("skipped_steps", 0))
        self.extra_state = dict(st.get("extra_state", {}))
        self.metrics.load_state_dict(st)
        self.resumed_from = self._resume_dir
        self._saved_step = self.step
        self.print(f"resumed from {self._resume_dir} (step {self.step}, epoch {self.epoch}, "
                   f"batch {self.batch_in_epoch})")
        return True

    # ------------------------------------------------------------------ the loop
    def train_steps(self, train_dl: Any) -> Iterator[list[Any]]:
        """Yield the micro-batches of each optimizer step until ``total_steps``, across epochs.

        A group has ``grad_accum_steps`` micro-batches (fewer at the end of an epoch). On resume the
        consumed batches of the current epoch are skipped (``accelerate.skip_first_batches``).
        """
        from accelerate import skip_first_batches

        if not self.total_steps:
            self.plan_steps(train_dl)
        accum = self.cfg.grad_accum_steps
        self._open_bar()
        start = time.perf_counter()
        try:
            yield from self._groups(train_dl, accum, skip_first_batches)
        finally:
            self.metrics.loop_time += time.perf_counter() - start

    def _groups(self, train_dl: Any, accum: int, skip_first_batches: Callable[..., Any]) -> Iterator[list[Any]]:
        while self.step < self.total_steps:
            _set_epoch(train_dl, self.epoch)
            loader = skip_first_batches(train_dl, self.batch_in_epoch) if self.batch_in_epoch else train_dl
            _set_epoch(loader, self.epoch)
            group: list[Any] = []
            for batch in loader:
                group.append(batch)
                if len(group) == accum:
                    self.batch_in_epoch += len(group)
                    yield group
                    self._stop_if_requested()
                    group = []
                    if self.step >= self.total_steps:
                        return
            if group:
                self.batch_in_epoch += len(group)
                yield group
                self._stop_if_requested()
                if self.step >= self.total_steps:
                    return
            self.epoch += 1
            self.batch_in_epoch = 0

    def _stop_if_requested(self) -> None:
        """At a step boundary: after SIGINT/SIGTERM (on any process), save a checkpoint and raise StopRequested."""
        signum = self._signals.signum or 0
        if self.accelerator.num_processes > 1:  # every process must stop at the same step (collectives)
            flag = self.accelerator.reduce(torch.tensor(float(signum), device=self.accelerator.device), "sum")
            signum = signum or (15 if float(flag) > 0 else 0)
        if not signum:
            return
        path = self.save_checkpoint() or self.latest_checkpoint()
        self._signals.restore()
        if self._bar is not None:
            self._bar.close()
            self._bar = None
        import signal

        raise StopRequested(f"{self.stage}: stopped by {signal.Signals(signum).name} after step {self.step}; "
                            f"checkpoint {path} saved; continue with --resume", signum)

    def accumulate(self, model: torch.nn.Module, micro_batches: list[Any],
                   loss_fn: Callable[[Any], tuple[torch.Tensor, dict[str, float]]], *,
                   count_fn: Callable[[Any], float] | None = None) -> dict[str, float]:
        """Forward and backward over one step's micro-batches; returns their mean stats plus ``train/loss``.

        Without ``count_fn`` each loss is a mean, scaled by ``1/len(micro_batches)``, and DDP averages the
        gradients over processes: exact for losses that are means over equally many terms per micro-batch
        (sequence-level losses on full batches: DPO, reward). With ``count_fn(batch) -> float`` (the number
        of loss terms of a micro-batch, e.g. its target tokens) ``loss_fn`` returns the SUM of its terms;
        the counts are all-reduced once per step and each sum is scaled by ``num_processes / global_count``
        (DDP's gradient average divides by ``num_processes`` again), so the step optimises the mean over
        every term of the global batch -- the same gradient whatever the split into micro-batches and
        processes (per-token losses: SFT). ``train/loss`` is then that global mean (after :meth:`track`'s
        mean over processes). The gradient all-reduce happens on the last micro-batch only. A non-finite
        loss is remembered for :meth:`optimizer_step`'s guard.
        """
        t = time.perf_counter()
        n = len(micro_batches)
        scale = 1.0 / n
        if count_fn is not None:
            count = torch.tensor(sum(float(count_fn(b)) for b in micro_batches), dtype=torch.float64,
                                 device=self.accelerator.device)
            if self.accelerator.num_processes > 1:
                count = self.accelerator.reduce(count, "sum")
            scale = self.accelerator.num_processes / max(float(count), 1.0)
        sums: dict[str, float] = {}
        tokens = 0.0
        model.train()
        for i, batch in enumerate(micro_batches):
            ctx = self.accelerator.no_sync(model) if i < n - 1 else _nullcontext()
            with ctx, self.accelerator.autocast():
                loss, stats = loss_fn(batch)
                if not torch.isfinite(loss.detach()).all():
                    self._nonfinite_loss = True
                self.accelerator.backward(loss * scale)
            sums["train/loss"] = sums.get("train/loss", 0.0) + float(loss.detach()) * scale
            for k, v in stats.items():
                if k == TOKENS_KEY:
                    tokens += float(v)
                else:
                    sums[k] = sums.get(k, 0.0) + float(v) / n
        self.metrics.train_time += time.perf_counter() - t
        if tokens:
            sums[TOKENS_KEY] = tokens
        return sums

    def optimizer_step(self, model: torch.nn.Module, optimizer: Any, scheduler: Any = None) -> dict[str, float]:
        """Clip, check, step. Returns ``train/grad_norm`` (before clipping) and ``train/learning_rate``.

        Non-finite guard: when any process saw a non-finite loss or the (all-reduced) gradient norm is
        non-finite, the update is skipped (``on_nonfinite: skip``; the step still counts) or a
        :class:`NonFiniteError` names the step, epoch and batch (``stop``). Parameters are never
        updated with a non-finite gradient, so no checkpoint holds one.
        """
        t = time.perf_counter()
        max_norm = self.cfg.max_grad_norm if self.cfg.max_grad_norm > 0 else float("inf")
        grad_norm = self.accelerator.clip_grad_norm_(model.parameters(), max_norm)
        grad_norm = float(grad_norm) if grad_norm is not None else float("nan")
        bad_loss = torch.tensor(float(self._nonfinite_loss), device=self.accelerator.device)
        if self.accelerator.num_processes > 1:
            bad_loss = self.accelerator.reduce(bad_loss, "sum")
        bad = bool(bad_loss.item() > 0) or not math.isfinite(grad_norm)
        self._nonfinite_loss = False
        lr = float(optimizer.param_groups[0]["lr"])
        self.advance_step()
        if bad:
            what = "loss" if bad_loss.item() > 0 else f"gradient norm ({grad_norm})"
            where = f"step {self.step} (epoch {self.epoch}, batches up to {self.batch_in_epoch} of that epoch)"
            optimizer.zero_grad(set_to_none=True)
            last = self.latest_checkpoint()
            self.guard.skip_or_stop(what, where=where, hint=f"; the last good checkpoint is {last}" if last else "")
        else:
            self.guard.ok()
            optimizer.step()
            if scheduler is not None:
                scheduler.step()
            optimizer.zero_grad(set_to_none=True)
        self.metrics.train_time += time.perf_counter() - t
        return {"train/grad_norm": grad_norm, "train/learning_rate": lr,
                "train/skipped": float(bad)}

    def advance_step(self) -> int:
        """Count one training step done and return the new ``step``: :meth:`optimizer_step` calls it; a stage
        whose step is not one optimizer step (PPO: a rollout and its update's many optimizer steps) calls it
        itself, once per step, before :meth:`track`."""
        self.step += 1
        return self.step

    def due(self, every: int) -> bool:
        """True when a periodic action (eval, save) falls on this step; the last step is left to the
        explicit final phase of the stage."""
        return every > 0 and self.step % every == 0 and self.step < self.total_steps

    # ------------------------------------------------------------------ metrics
    def track(self, stats: dict[str, float]) -> None:
        """Accumulate one step's training stats; every ``log_every`` steps (and at the last step) log the
        window means, reduced across processes, with ``train/epoch`` and ``train/tokens_per_second``."""
        m = self.metrics
        m.add(stats)
        if self._bar is not None:
            self._bar.update(1)
        if self.step % self.cfg.log_every and self.step != self.total_steps:
            return
        keys, local = m.window_means()
        vec = torch.tensor(local + [m.window_tokens], dtype=torch.float64, device=self.accelerator.device)
        if self.accelerator.num_processes > 1:
            vec = self.accelerator.reduce(vec, "sum")
            vec[:-1] /= self.accelerator.num_processes
        # Throughput over the time spent in forward/backward/step (evaluation and checkpoints excluded).
        elapsed = max(m.train_time - m.window_start, 1e-9)
        metrics = {k: float(v) for k, v in zip(keys, vec[:-1].tolist())}
        if "train/skipped" in metrics:
            metrics.pop("train/skipped")
            metrics["train/skipped_steps"] = float(self.skipped_steps)
        metrics["train/epoch"] = self.epoch + self.batch_in_epoch / max(1, self.progress.epoch_batches)
        tokens = float(vec[-1])
        if tokens:
            metrics["train/tokens_per_second"] = tokens / elapsed
            m.total_tokens += tokens
        self.log(metrics)
        m.last_train_metrics = metrics
        if self._bar is not None:
            post = {"loss": f"{metrics.get('train/loss', float('nan')):.4f}",
                    "lr": f"{metrics.get('train/learning_rate', 0.0):.2e}"}
            if tokens:
                post["tok/s"] = f"{tokens / elapsed:,.0f}"
            self._bar.set_postfix(post, refresh=False)
        m.close_window()

    def log(self, metrics: dict[str, float], step: int | None = None) -> None:
        """Write already-global metrics at ``step`` (default: the current step) to metrics.jsonl and the
        trackers (main process only)."""
        step = self.step if step is None else step
        if self.is_main:
            self.logger.log(metrics, step)
        self.accelerator.log({k: v for k, v in metrics.items() if isinstance(v, (int, float))}, step=step)

    def print(self, *args: Any) -> None:
        """Print on the main process only (through tqdm, so the bar survives)."""
        if not self.is_main:
            return
        if self._bar is not None:
            import sys

            self._bar.write(" ".join(map(str, args)), file=sys.stderr)  # where the bar is (tqdm's default: stdout)
        else:
            import sys

            print(*args, file=sys.stderr, flush=True)

    # ------------------------------------------------------------------ data-parallel helpers
    def map_sharded(self, fn: Callable[[list[Any]], list[Any]], items: Sequence[Any]) -> list[Any]:
        """``fn`` applied to this process's contiguous ``1/num_processes`` share of ``items``, the results of
        every process gathered in order on every process: a no-grad pass over a data set (DPO's reference
        log-probs) split across processes. ``fn(part)`` returns one result per item of ``part``."""
        k, i, n = self.accelerator.num_processes, self.accelerator.process_index, len(items)
        if k == 1:
            return list(fn(list(items)))
        from accelerate.utils import gather_object

        part = list(fn(list(items[n * i // k: n * (i + 1) // k])))
        return list(gather_object(part))

    @property
    def fsdp(self) -> bool:
        """True under FSDP (GPUs, or CPU processes switched by :func:`shard_on_cpu`)."""
        return "FSDP" in str(self.accelerator.distributed_type).upper()

    @property
    def sharded(self) -> bool:
        """True when no process holds the full weights (FSDP, DeepSpeed ZeRO-3)."""
        acc = self.accelerator
        dtype = str(acc.distributed_type).upper()
        if self.fsdp:
            return True
        plugin = getattr(acc.state, "deepspeed_plugin", None)
        return "DEEPSPEED" in dtype and plugin is not None and int(getattr(plugin, "zero_stage", 0) or 0) == 3

    def full_weights(self, model: torch.nn.Module) -> Any:
        """A context in which every process holds ``model``'s full weights, so that it can run the model (or a
        submodule) alone, as often as it likes: PPO's sampling (each process generates for its own prompts and
        stops when its own rows end), a main-process-only evaluation. Under FSDP2 each sharded module is
        all-gathered once on entry (resharding after forward off) and resharded on exit -- the full model's
        memory for the duration, as DeepSpeed-Chat's hybrid engine gathers for generation (Yao et al. 2023).
        Elsewhere it does nothing. Every process must enter it."""
        import contextlib

        return _Unsharded(model) if self.fsdp else contextlib.nullcontext()

    def grad_clipper(self, model: torch.nn.Module) -> Callable[[Iterable[torch.nn.Parameter], float], Any]:
        """``clip(params, max_norm) -> total norm`` (:func:`rl_core.ppo.ppo_update`'s ``clip_grad_norm``):
        ``accelerator.clip_grad_norm_``. Under FSDP2 it clips ``model.parameters()`` as they are at the call: the
        root module's parameters are other objects between a no-grad forward and the next backward (kept
        unsharded), and accelerate's FSDP clip needs exactly the model's current parameters."""
        acc = self.accelerator
        if not self.fsdp:
            return acc.clip_grad_norm_
        return lambda _params, max_norm: acc.clip_grad_norm_(list(model.parameters()), max_norm)

    def unwrap(self, model: torch.nn.Module) -> torch.nn.Module:
        """The module a stage trains, out of accelerate's wrappers (DDP, mixed precision, ``--compile``'s compiled
        regions): its parameters carry the model's own names (no ``_orig_mod.``), for saving and counting."""
        return self.accelerator.unwrap_model(model, keep_torch_compile=False)

    def full_state_dict(self, model: torch.nn.Module, prefix: str = "") -> dict[str, torch.Tensor] | None:
        """The full (gathered) state dict of the prepared ``model`` under FSDP / ZeRO-3, the keys under ``prefix``
        with the prefix removed (``"policy."`` for one submodule); None when the weights are not sharded (save the
        module itself). A collective: every process must call it; the dict is the main process's."""
        if not self.sharded:
            return None
        state = dict(self.accelerator.get_state_dict(model) or {})
        # tied parameters (lm_head and embed_tokens) come back as separate gathered copies: one tensor again, as
        # in the model, so that save_pretrained leaves the tied name out as it does on a single process
        aliases: dict[int, list[str]] = {}
        for name, p in self.unwrap(model).named_parameters(remove_duplicate=False):
            aliases.setdefault(id(p), []).append(name)
        for names in aliases.values():
            present = [n for n in names if n in state]
            for n in present[1:]:
                state[n] = state[present[0]]
        return {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}

    def sum_over_processes(self, value: torch.Tensor) -> torch.Tensor:
        """A tensor summed over all processes (every process must call it; one process: itself), e.g.
        :func:`rl_core.masked.masked_whiten`'s ``all_reduce``."""
        if self.accelerator.num_processes == 1:
            return value
        return self.accelerator.reduce(value.clone(), "sum")

    def require_full_weights(self, what: str, *, gathered: bool = False) -> None:
        """A one-line UserError when ``what`` needs the full model on one process but the weights are sharded.
        ``gathered=True``: the stage gathers them itself under FSDP (:meth:`full_weights`, :meth:`full_state_dict`),
        so only DeepSpeed ZeRO-3 is refused."""
        if self.sharded and not (gathered and self.fsdp):
            raise UserError(f"{self.stage}: {what} needs the full weights on each process, which "
                            f"{self.accelerator.distributed_type} shards; use configs/accelerate/ddp_multi_gpu.yaml "
                            "or deepspeed_zero2.yaml (docs/distributed.md)")

    @property
    def resume_processes(self) -> int:
        """The process count of the checkpoint this run will resume from (``num_processes`` when none): data
        consumed before the checkpoint was dealt out ``resume_processes`` batches at a time."""
        st = self._resume_state or {}
        return int(st.get("num_processes", self.accelerator.num_processes))

    def mean_over_processes(self, value: float) -> float:
        """The mean of a per-process scalar over all processes (every process must call it)."""
        return self._reduce_scalar(value, "mean")

    def total_over_processes(self, value: float) -> float:
        """The sum of a per-process scalar over all processes (every process must call it), e.g. a count that
        the processes' shares do not split evenly."""
        return self._reduce_scalar(value, "sum")

    def _reduce_scalar(self, value: float, op: str) -> float:
        if self.accelerator.num_processes == 1:
            return float(value)
        t = torch.tensor(float(value), dtype=torch.float64, device=self.accelerator.device)
        return float(self.accelerator.reduce(t, op))

    # ------------------------------------------------------------------ evaluation
    @torch.no_grad()
    def evaluate(self, model: torch.nn.Module, eval_dl: Iterable[Any],
                 eval_fn: Callable[[torch.nn.Module, Any], dict[str, torch.Tensor]]) -> dict[str, float]:
        """Totals of ``eval_fn``'s per-example tensors over the whole eval set, across processes."""
        was_training = model.training
        model.eval()
        totals: dict[str, float] = {}
        for batch in eval_dl:
            with self.accelerator.autocast():
                per_example = eval_fn(model, batch)
            gathered = self.accelerator.gather_for_metrics({k: v.detach().float() for k, v in per_example.items()})
            for k, v in gathered.items():
                totals[k] = totals.get(k, 0.0) + float(v.sum())
        model.train(was_training)
        return totals

    # ------------------------------------------------------------------ checkpoints
    def save_checkpoint(self) -> Path | None:
        """Atomically write ``checkpoints/step-NNNNNNN`` (no-op when this step is already saved).

        All processes call it (``save_state`` writes per-process RNG files); the main process renames the
        temporary directory into place and prunes to ``keep_checkpoints``. Refuses (NonFiniteError) to save
        non-finite parameters.
        """
        if self._saved_step == self.step:
            return None
        acc = self.accelerator
        check_finite_parameters(((n, p) for m in self._models for n, p in self.unwrap(m).named_parameters()),
                                self.stage, f"step {self.step}")
        root = self.out / CHECKPOINT_DIR
        final = step_dir(root, self.step)
        tmp = begin_checkpoint(root, self.step) if self.is_main else None
        acc.wait_for_everyone()
        tmp = tmp or root / f".tmp-{final.name}"  # the other processes write into the main process's directory
        notice = logging.getLogger("accelerate.utils.other")
        quiet = TiedAliasNotice(m for m in map(self.unwrap, self._models))
        notice.addFilter(quiet)
        try:
            acc.save_state(str(tmp))
            acc.wait_for_everyone()  # every process's files are in tmp before it is sealed and renamed
            if self.is_main:
                pr = self.progress
                state = {"step": pr.step, "epoch": pr.epoch, "batch_in_epoch": pr.batch_in_epoch,
                         "total_steps": pr.total_steps, "skipped_steps": self.skipped_steps,
                         "extra_state": pr.extra_state,
                         # the process layout, so a resume on another number of processes can carry the position
                         "num_processes": acc.num_processes, "distributed_type": str(acc.distributed_type),
                         "epoch_batches": pr.epoch_batches,
                         # the open logging window, so a resumed run logs the same window means, and the
                         # metrics.jsonl rows written so far: a resumed run keeps exactly these
                         **self.metrics.state_dict()}
                write_json(tmp / TRAINER_STATE, state)
                seal_checkpoint(tmp, final)  # the manifest last, then the atomic rename
        except (*io_errors(), UserError) as e:  # a full disk: the earlier checkpoints are untouched
            if self.is_main:
                shutil.rmtree(tmp, ignore_errors=True)
            raise write_failure(self.stage, final, root, e, marker=TRAINER_STATE) from None
        finally:
            notice.removeFilter(quiet)
        if self.is_main:
            prune_checkpoints(root, self.cfg.keep_checkpoints, marker=TRAINER_STATE)
        acc.wait_for_everyone()
        self._saved_step = self.step
        return final

    # ------------------------------------------------------------------ the stage prologue and epilogue
    def initial_evaluation(self, evaluate: Callable[[], dict[str, float]],
                           data: dict[str, float] | None = None) -> dict[str, float]:
        """The prologue every stage runs after :meth:`setup_training`: at step 0, ``evaluate()`` the starting
        model and log it with the ``data`` counts (:func:`data_metrics`); it is kept in ``extra_state``, so a
        resumed run returns the same result without evaluating again. Returns the initial evaluation."""
        if self.step == 0:
            initial = evaluate()
            if initial or data:
                self.log({**initial, **(data or {})})
            self.extra_state["initial_eval"] = initial
        return self.extra_state.get("initial_eval", {})

    def final_evaluation(self, evaluate: Callable[[], dict[str, float]]) -> dict[str, float]:
        """The epilogue before :meth:`finish`: the final checkpoint, then ``evaluate()`` the trained model and
        log it (when it returns anything). Returns the final evaluation."""
        self.save_checkpoint()
        final = evaluate()
        if final:
            self.log(final)
        return final

    # ------------------------------------------------------------------ the end
    def finish(self, model: torch.nn.Module | None, tokenizer: Any, summary: dict[str, Any],
               state_dict: dict[str, torch.Tensor] | None = None) -> dict[str, Any]:
        """Save the final model as a plain HF directory in ``output_dir`` (when ``model`` is given) and
        write ``summary.json`` (the stage's summary plus steps, runtime, throughput). Returns the summary.
        ``state_dict``: the model's weights when the stage gathered them itself (a submodule of the prepared
        model under FSDP, :meth:`full_state_dict`); otherwise they are gathered here when sharded."""
        if self._bar is not None:
            self._bar.close()
            self._bar = None
        acc = self.accelerator
        acc.wait_for_everyone()
        full = {"stage": self.stage, "steps": self.step, "total_steps": self.total_steps,
                "epochs_completed": self.epoch, "skipped_steps": self.skipped_steps,
                "resumed_from": str(self.resumed_from) if self.resumed_from else None,
                "num_processes": acc.num_processes, "runtime_s": time.perf_counter() - self._t0,
                "train_time_s": self.metrics.train_time, "loop_time_s": self.metrics.loop_time}
        if self.metrics.total_tokens and self.metrics.train_time:
            full["train_tokens"] = self.metrics.total_tokens
            # tokens are summed over processes; times are one process's wall time, in forward/backward/step
            # only (train_) or in the whole loop including data, logging, periodic eval and saves (loop_)
            full["train_tokens_per_second"] = self.metrics.total_tokens / self.metrics.train_time
            full["loop_tokens_per_second"] = self.metrics.total_tokens / max(self.metrics.loop_time, 1e-9)
        full.update(summary)
        # FSDP / ZeRO-3 shard the weights: gathering them is a collective, on every process (DDP: nothing to do)
        if state_dict is None and model is not None and self.sharded:
            state_dict = self.full_state_dict(model)
        if self.is_main:
            try:
                if model is not None:
                    models.save_model(self.unwrap(model), tokenizer, self.out, state_dict=state_dict)
                write_json(self.out / SUMMARY_FILE, full)
            except (*io_errors(), UserError) as e:
                last = self.latest_checkpoint()
                raise UserError(f"{self.stage}: could not save the final model in {self.out} ({io_reason(e)}); "
                                f"the trained state is in {last}: free space and rerun with --resume") from None
        acc.wait_for_everyone()
        self.logger.close()
        # accelerate's end_training() would also destroy the process group, which the next stage of this
        # process (the pipeline) still needs: end the trackers only; end_processes() closes the group.
        for tracker in acc.trackers:
            tracker.finish()
        self._signals.restore()
        if self._signals.requested:  # a signal during the final phase: the run is complete, stop after it
            raise StopRequested(f"{self.stage}: finished, then stopped by {self._signals.name}", self._signals.signum)
        if self.step and self.skipped_steps >= self.step:
            # no silent success: a run that never updated its model (e.g. every loss NaN) must not exit 0
            raise UserError(f"{self.stage}: every one of the {self.step} steps was skipped (a NaN/inf loss or "
                            f"gradient each time): the model in {self.out} is unchanged; check the data and lr")
        return full

    # ------------------------------------------------------------------ internals
    def _open_bar(self) -> None:
        if self._bar is not None or not self.is_main:
            return
        from tqdm.auto import tqdm

        self._bar = tqdm(total=self.total_steps, initial=self.step, desc=self.stage, dynamic_ncols=True,
                         unit="step", leave=True)


def use_cpu() -> bool:
    """True on a machine without an accelerator: the engine then runs on CPU, gloo between processes."""
    return not (torch.accelerator.is_available() if hasattr(torch, "accelerator") else torch.cuda.is_available())


def num_launched_processes() -> int:
    """How many processes `accelerate launch` / torchrun started for this run (1 when not launched)."""
    return int(os.environ.get("WORLD_SIZE", "1") or 1)


def shard_on_cpu(accelerator: Any) -> None:
    """FSDP without an accelerator: switch a gloo ``MULTI_CPU`` run launched with an FSDP config
    (``ACCELERATE_USE_FSDP`` and the ``FSDP_*`` variables the launcher sets) to accelerate's FSDP code path.

    accelerate 1.16 enables FSDP only for accelerator process groups (``AcceleratorState`` sets
    ``DistributedType.FSDP`` when the type is ``MULTI_GPU``, ``MULTI_XPU``, ...; ``MULTI_CPU`` is not among them),
    so with ``cpu=True`` it keeps the FSDP variables and silently runs plain data parallelism. torch's FSDP2
    (``fully_shard``) itself runs on a CPU device mesh with gloo (all-gather and reduce-scatter are gloo
    collectives), so the state is switched to ``DistributedType.FSDP`` with the plugin the launch describes;
    ``prepare``, ``clip_grad_norm_``, ``save_state``/``load_state`` (sharded, ``torch.distributed.checkpoint``) and
    ``get_state_dict`` then take their FSDP branches. A no-op elsewhere (GPUs: accelerate does it itself).
    """
    from accelerate.state import PartialState
    from accelerate.utils import DistributedType, FullyShardedDataParallelPlugin

    state = accelerator.state
    if not (use_cpu() and accelerator.num_processes > 1):
        return
    if os.environ.get("ACCELERATE_USE_DEEPSPEED", "false").lower() == "true":
        _deepspeed_on_cpu(state)
        return
    wanted = os.environ.get("ACCELERATE_USE_FSDP", "false").lower() == "true"
    if not wanted or getattr(state, "fsdp_plugin", None) is not None:
        return
    plugin = FullyShardedDataParallelPlugin()  # from the launch's FSDP_* variables
    if plugin.fsdp_version != 2:
        raise UserError("FSDP on CPU needs FSDP2: set fsdp_version: 2 in the accelerate config "
                        "(configs/accelerate/fsdp_cpu.yaml)")
    if state.mixed_precision != "no":
        plugin.set_mixed_precision(state.mixed_precision)
    state.fsdp_plugin = plugin
    # AcceleratorState copies PartialState's shared dict whenever it is built again: set the type in both
    state.distributed_type = PartialState._shared_state["distributed_type"] = DistributedType.FSDP


def _deepspeed_on_cpu(state: Any) -> None:
    """:func:`shard_on_cpu` for a DeepSpeed launch (``ACCELERATE_USE_DEEPSPEED``): accelerate 1.16 selects
    ``DistributedType.DEEPSPEED`` only without ``cpu=True``; DeepSpeed's CPU accelerator runs ZeRO over gloo."""
    from accelerate.state import PartialState
    from accelerate.utils import DeepSpeedPlugin, DistributedType

    if getattr(state, "deepspeed_plugins", None) is not None:
        return
    plugin = DeepSpeedPlugin()  # from the launch's ACCELERATE_DEEPSPEED_* variables
    plugin.set_mixed_precision(state.mixed_precision)
    plugin.select(_from_accelerator_state=True)
    state.deepspeed_plugins = plugin
    state.distributed_type = PartialState._shared_state["distributed_type"] = DistributedType.DEEPSPEED


class _Unsharded:
    """Every FSDP2 module of ``model`` all-gathered on entry and kept so through forwards; resharded on exit."""

    def __init__(self, model: torch.nn.Module):
        from torch.distributed.fsdp import FSDPModule

        self.modules = [m for m in model.modules() if isinstance(m, FSDPModule)]
        self.saved: list[bool] = []

    def __enter__(self) -> None:
        if self.modules:
            # the root's lazy initialisation (a root forward's first act) before any submodule runs alone: a block
            # run first would initialise as a root of its own, and the real root's forward would then fail
            self.modules[0]._get_fsdp_state()._lazy_init()
        for m in self.modules:
            groups = m._get_fsdp_state()._fsdp_param_groups
            # (a group reshards after forward iff it has a post-forward mesh: what set_reshard_after_forward sets)
            self.saved.append(any(g.post_forward_mesh_info is not None for g in groups) if groups else True)
            m.set_reshard_after_forward(False, recurse=False)
            m.unshard()

    def __exit__(self, *exc: Any) -> None:
        for m, saved in zip(self.modules, self.saved):
            m.reshard()
            m.set_reshard_after_forward(saved, recurse=False)
        self.saved = []


def run_on_main(fn: Callable[[], Any]) -> Any:
    """``fn()`` on the main process only, when this is one of several launched processes; its result is
    shared with every process, and so is a :class:`UserError` (each process raises the same one-line error,
    rather than the others waiting for a main process that has gone). Without a launch it is ``fn()``.

    For the work a run does once, outside the training loop: preparing the output directory (the CLI) and
    the pipeline's bookkeeping and single-process stages. The result must be picklable.
    """
    if num_launched_processes() <= 1:
        return fn()
    from accelerate import PartialState
    from accelerate.utils import broadcast_object_list

    # initialises the process group, as the Accelerator would, with a timeout long enough for the main process
    # to run a single-process pipeline stage (preferences, evaluation) while the others wait
    state = PartialState(cpu=use_cpu(), timeout=PROCESS_GROUP_TIMEOUT)
    if state.num_processes <= 1:
        return fn()
    box: list[Any] = [None]
    error: BaseException | None = None
    if state.is_main_process:
        try:
            box = [("ok", fn())]
        except UserError as e:
            box, error = [("user", str(e))], e
        except BaseException as e:  # noqa: BLE001 -- told to the other processes, then re-raised here
            box, error = [("error", f"{type(e).__name__}: {e}")], e
    broadcast_object_list(box, from_process=0)
    if error is not None:
        raise error
    kind, value = box[0]
    if kind == "user":
        raise UserError(value)
    if kind == "error":
        raise RuntimeError(f"the main process failed: {value}")
    return value


def end_processes() -> None:
    """Close the process group of a launched run (at the end of a command; a no-op without one)."""
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        torch.distributed.destroy_process_group()


def release_freed_memory(enabled: bool) -> None:
    """Fix glibc's mmap threshold at its initial 128 KiB (``mallopt(M_MMAP_THRESHOLD)``), for this process.

    Why: glibc raises the threshold each time a large mmapped block is freed (up to 32 MiB), so after the first
    step a model's activations (a few MiB each) are carved from the heap, and what a step frees stays resident
    in fragments: on a 135M-shape LoRA DPO step about 400 MiB above the live tensors (peak RSS 1.77-1.79 GiB,
    1.41 GiB with the fixed threshold). With the threshold fixed each such block is its own mapping, returned to
    the OS on free -- and faulted in afresh on every allocation, which is why it is off by default: a LoRA
    forward + backward took 44 s vs 27 s per iteration with 2 threads (paired, in one process, under load 3-4).
    The setting is process-wide and stays; elsewhere (not glibc) a no-op."""
    import ctypes
    import ctypes.util

    if not enabled or not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        libc.mallopt(-3, 128 * 1024)  # M_MMAP_THRESHOLD (malloc.h); setting it disables the dynamic threshold
    except (OSError, AttributeError):
        pass


def start_run(cfg: TrainConfig, *, stage: str, resume: bool = False) -> Run:
    """Create the accelerator, seed everything, open the output directory and find the checkpoint to
    resume from. ``resume`` with no checkpoint yet starts from scratch (a run killed before its first save).
    """
    from accelerate import Accelerator
    from accelerate.state import AcceleratorState, GradientState
    from accelerate.utils import ProjectConfiguration, set_seed

    # Stages run one after another in one process (the pipeline, the tests): accelerate's shared state
    # would otherwise pin the first stage's precision. The process group (PartialState) is kept.
    AcceleratorState._reset_state(reset_partial_state=False)
    GradientState._reset_state()
    set_fast_forward(cfg.fast_forward)
    release_freed_memory(cfg.release_memory)
    out = Path(cfg.output_dir)
    log_with = "tensorboard" if cfg.tensorboard and _has_tensorboard() else None
    # cpu=True on machines without an accelerator, so that `accelerate launch --multi_gpu --num_processes 2`
    # (torchrun env vars) gives a gloo MULTI_CPU group rather than independent single processes.
    dynamo = None
    if cfg.compile:
        import torch._dynamo
        from accelerate.utils import TorchDynamoPlugin

        torch._dynamo.config.suppress_errors = True  # the fallback: what inductor cannot compile runs eagerly
        # regional compilation: each repeated decoder layer is compiled in turn, so the compiler's cache serves
        # the 2nd..Nth (one layer's compile, not the whole model's); dynamic shapes, so a new batch length
        # does not recompile. The compiled layers are transformers' own, so the lean forward stands aside
        dynamo = TorchDynamoPlugin(backend="inductor", use_regional_compilation=True, dynamic=True)
        set_fast_forward("off")
    accelerator = Accelerator(mixed_precision="bf16" if cfg.precision == "bf16" else "no", cpu=use_cpu(),
                              log_with=log_with, step_scheduler_with_optimizer=False, dynamo_plugin=dynamo,
                              project_config=ProjectConfiguration(project_dir=str(out),
                                                                  logging_dir=str(out / "tensorboard")))
    shard_on_cpu(accelerator)
    if "DEEPSPEED" in str(accelerator.distributed_type).upper() and cfg.grad_accum_steps > 1:
        # accelerate's DeepSpeed backward also steps the DeepSpeed engine, on every micro-batch of our groups
        raise UserError(f"{stage}: grad_accum_steps {cfg.grad_accum_steps} under DeepSpeed: the DeepSpeed engine "
                        "steps on every micro-batch; set grad_accum_steps: 1 and raise batch_size")
    set_seed(cfg.seed)
    resume_dir, resume_state = None, None
    root = out / CHECKPOINT_DIR
    if resume:
        resume_dir = usable_checkpoint(root, report=accelerator.is_main_process)
        if resume_dir is not None:
            resume_state = json.loads((resume_dir / TRAINER_STATE).read_text())
    if accelerator.is_main_process:
        out.mkdir(parents=True, exist_ok=True)
        # Half-written checkpoints and files of a killed run are never resumed from; a fresh run drops old ones.
        discard_partial(root)
        discard_partial_writes(out)
        if not resume and root.is_dir():
            shutil.rmtree(root)
    accelerator.wait_for_everyone()
    run = Run(cfg, stage, accelerator, resume_dir, resume_state)
    if log_with:
        accelerator.init_trackers(stage)
    return run


# ----------------------------------------------------------------------------- helpers
def data_metrics(stats: Any, unit: str = "examples") -> dict[str, float]:
    """The training set's counts as the step-0 ``data/*`` metrics: ``data/train_<unit>`` (``stats.<unit>``, e.g.
    examples or pairs), ``data/train_invalid``, ``data/train_truncated``, ``data/train_dropped``."""
    return {f"data/train_{unit}": getattr(stats, unit), "data/train_invalid": stats.rows_invalid,
            "data/train_truncated": stats.truncated, "data/train_dropped": stats.dropped_too_long}


def resume_position(epoch: int, batch_in_epoch: int, epoch_batches: int, saved_processes: int, processes: int, *,
                    max_steps: int, saved_type: str = "", now_type: str = "") -> tuple[int, int]:
    """``(epoch, batch_in_epoch)`` to resume from on ``processes`` processes, for a checkpoint written by
    ``saved_processes`` that had consumed ``batch_in_epoch`` of its ``epoch_batches`` per-process batches of
    ``epoch``. Raises :class:`UserError` (one line) when the run cannot continue on the new count.

    The data order does not depend on the process count (:class:`EpochSampler`: a function of seed and
    epoch; accelerate deals batch ``j`` of it to process ``j % processes``), so after ``b`` batches on each
    of ``n`` processes the first ``b * n`` batches of the epoch are consumed, whatever the layout. That
    carries over when ``b * n`` is a multiple of the new count. It does not when the checkpoint is a
    DeepSpeed one (its optimizer state is partitioned per process), or when the run's length is
    ``num_epochs`` rather than ``max_steps`` (the number of steps, and so the learning-rate schedule, would
    change mid-run).
    """
    if saved_type and now_type and ("FSDP" in saved_type.upper()) != ("FSDP" in now_type.upper()):
        # an FSDP checkpoint holds each process's shard (torch.distributed.checkpoint), a DDP / 1-process one full
        # copies: accelerate loads each only under its own kind
        kind = "sharded by FSDP" if "FSDP" in saved_type.upper() else f"unsharded ({saved_type})"
        raise UserError(f"cannot resume: the checkpoint is {kind} and this run is {now_type}; resume with the "
                        f"accelerate config that wrote it ({saved_processes} process(es))")
    if saved_processes == processes:
        return epoch, batch_in_epoch
    where = f"the checkpoint was written by {saved_processes} process(es), this run has {processes}"
    if "DEEPSPEED" in saved_type.upper() or "DEEPSPEED" in now_type.upper():
        raise UserError(f"cannot resume: {where}, and DeepSpeed checkpoints are partitioned per process; "
                        f"resume with {saved_processes} processes")
    if not max_steps:
        raise UserError(f"cannot resume: {where}, and the run is planned in num_epochs, so its number of steps "
                        f"(and learning-rate schedule) depends on the process count; resume with "
                        f"{saved_processes} processes (or start a run with max_steps)")
    if epoch_batches and batch_in_epoch >= epoch_batches:  # the checkpoint closed its epoch
        return epoch + 1, 0
    consumed = batch_in_epoch * saved_processes
    if consumed % processes:
        raise UserError(f"cannot resume: {where}, and the {consumed} batches it consumed of epoch {epoch} do not "
                        f"split evenly over {processes} processes; resume with a process count that divides "
                        f"{consumed}")
    return epoch, consumed // processes


def latest_checkpoint(output_dir: str | Path) -> Path | None:
    """The newest complete checkpoint directory of a run (None when there is none)."""
    return _latest_in(Path(output_dir) / CHECKPOINT_DIR, TRAINER_STATE)


def _set_epoch(loader: Any, epoch: int) -> None:
    if hasattr(loader, "set_epoch"):
        loader.set_epoch(epoch)
    sampler = getattr(loader, "sampler", None)
    for obj in (sampler, getattr(getattr(loader, "batch_sampler", None), "sampler", None)):
        if isinstance(obj, EpochSampler):
            obj.set_epoch(epoch)


def _has_tensorboard() -> bool:
    import importlib.util

    return importlib.util.find_spec("tensorboard") is not None


class _nullcontext:
    def __enter__(self) -> None:
        return None

    def __exit__(self, *exc: Any) -> None:
        return None
