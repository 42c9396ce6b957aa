"""Atomic, verifiable, rotating checkpoints: the one checkpoint/resume layer of the LM stages and of control.

A checkpoint is a DIRECTORY ``ROOT/step-NNNNNNN`` holding whatever files its writer puts there (accelerate's
``save_state`` plus ``trainer_state.json`` for the LM engine; one ``torch.save`` file for control) and a
``manifest.json`` (size and xxh3-128 checksum of every other file, :func:`rl_core.infra.runs.write_manifest`) written LAST.
A directory whose manifest is missing or disagrees with its files is incomplete or damaged, and resume passes
over it. ``ROOT`` is usually ``output_dir/checkpoints`` (:data:`CHECKPOINT_DIR`).

Writing, in one process::

    path = write_checkpoint(root, step, lambda d: torch.save(state, d / "state.pt"), keep=2, what="control")

which is, step by step (the LM engine calls the steps itself, because every process writes into ``tmp`` between
them and the main process alone seals and prunes)::

    tmp = begin_checkpoint(root, step)               # ROOT/.tmp-step-NNNNNNN, empty
    ...                                              # write the files into tmp
    final = seal_checkpoint(tmp, step_dir(root, step))   # manifest last, then rename into place
    prune_checkpoints(root, keep)                    # only the newest `keep` stay

The rename is atomic, so a run killed at any moment leaves either the old set of checkpoints or the new one,
plus at most a ``.tmp-step-*`` directory that :func:`discard_partial` removes at the next start. A full disk
(``OSError``; safetensors' ``SafetensorError``, see :func:`io_errors`) leaves the earlier checkpoints untouched.

Reading::

    list_checkpoints(root)       # sealed step-N directories, oldest first (marker: the file that must exist)
    latest_checkpoint(root)      # the newest of them, or None
    usable_checkpoint(root)      # the newest whose files match its manifest; damaged newer ones are reported
                                 # on stderr, one line each, and passed over; None: start from scratch
    checkpoint_step(path)        # N of step-N

Stdlib only (plus :mod:`rl_core.infra.runs`); what goes inside a checkpoint is the caller's business.
"""

from __future__ import annotations

import os
import shutil
import sys
from collections.abc import Callable
from pathlib import Path

from rl_core.infra.config import UserError
from rl_core.infra.runs import (
    MANIFEST_FILE,
    TORCH_WRITE_FAILURES,
    free_space,
    manifest_problem,
    os_error_text,
    write_manifest,
)

__all__ = ["CHECKPOINT_DIR", "MANIFEST_FILE", "step_dir", "tmp_dir", "checkpoint_step", "begin_checkpoint",
           "seal_checkpoint", "prune_checkpoints", "write_checkpoint", "list_checkpoints", "latest_checkpoint",
           "usable_checkpoint", "discard_partial", "io_errors", "io_reason", "write_failure"]

CHECKPOINT_DIR = "checkpoints"
PREFIX = "step-"
TMP_PREFIX = ".tmp-"
WIDTH = 7  # step-0000042: sortable by name for runs of up to 10 million steps (steps are parsed, not compared)


def step_dir(root: str | Path, step: int, width: int = WIDTH) -> Path:
    """``ROOT/step-NNNNNNN``: where the checkpoint of ``step`` lives once sealed."""
    return Path(root) / f"{PREFIX}{step:0{width}d}"


def tmp_dir(root: str | Path, step: int, width: int = WIDTH) -> Path:
    """``ROOT/.tmp-step-NNNNNNN``: where it is written before the rename."""
    return Path(root) / f"{TMP_PREFIX}{PREFIX}{step:0{width}d}"


def checkpoint_step(path: str | Path) -> int:
    """The step of a ``step-N`` directory."""
    return int(Path(path).name[len(PREFIX):])


def _step_dirs(root: Path) -> list[Path]:
    """Every ``step-N`` directory under ``root``, sealed or not, oldest first."""
    if not root.is_dir():
        return []
    found = [p for p in root.iterdir() if p.is_dir() and p.name.startswith(PREFIX) and p.name[len(PREFIX):].isdigit()]
    return sorted(found, key=checkpoint_step)


def list_checkpoints(root: str | Path, marker: str = MANIFEST_FILE) -> list[Path]:
    """The ``step-N`` directories under ``root`` that hold ``marker``, oldest first."""
    return [p for p in _step_dirs(Path(root)) if (p / marker).is_file()]


def latest_checkpoint(root: str | Path, marker: str = MANIFEST_FILE) -> Path | None:
    """The newest checkpoint directory holding ``marker`` (None when there is none); not verified."""
    found = list_checkpoints(root, marker)
    return found[-1] if found else None


def usable_checkpoint(root: str | Path, report: bool = True) -> Path | None:
    """The newest checkpoint whose files match its manifest (sizes and sha256); None when there is none.

    Each newer damaged or incomplete checkpoint is reported in one line on stderr (when ``report``) and passed
    over; when none is usable the caller starts from scratch, as a run killed before its first checkpoint does.
    """
    usable, bad = None, []
    for ckpt in reversed(_step_dirs(Path(root))):  # also those missing files: the manifest names what is missing
        problem = manifest_problem(ckpt / MANIFEST_FILE)
        if problem is None:
            usable = ckpt
            break
        bad.append((ckpt, problem))
    if report:
        then = f"resuming from {usable.name}" if usable else "starting from scratch"
        for b, why in bad:
            print(f"warning: checkpoint {b} is damaged or incomplete ({why}); {then}", file=sys.stderr, flush=True)
    return usable


def discard_partial(root: str | Path) -> None:
    """Remove the half-written ``.tmp-*`` directories of a killed run (they are never resumed from)."""
    root = Path(root)
    for tmp in root.glob(f"{TMP_PREFIX}*") if root.is_dir() else []:
        shutil.rmtree(tmp, ignore_errors=True)


def begin_checkpoint(root: str | Path, step: int, width: int = WIDTH) -> Path:
    """Create the empty temporary directory of ``step``'s checkpoint (a leftover of the same step is removed)."""
    tmp = tmp_dir(root, step, width)
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    return tmp


def seal_checkpoint(tmp: str | Path, final: str | Path) -> Path:
    """Write ``tmp``'s manifest (last: sizes and checksums of every file, checked on resume) and rename ``tmp`` to
    ``final``, replacing an older checkpoint of the same step."""
    tmp, final = Path(tmp), Path(final)
    write_manifest(tmp / MANIFEST_FILE)
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    return final


def prune_checkpoints(root: str | Path, keep: int, marker: str = MANIFEST_FILE) -> None:
    """Delete all but the newest ``keep`` checkpoints (``keep >= 1``)."""
    for old in list_checkpoints(root, marker)[:-keep]:
        shutil.rmtree(old, ignore_errors=True)


def io_errors() -> tuple[type[BaseException], ...]:
    """Exceptions a failed write raises: OSError; safetensors' SafetensorError (its report of a full disk);
    and RuntimeError, which is how ``torch.save`` (accelerate's ``optimizer.bin``, control's ``state.pt``)
    reports one (``[enforce fail at inline_container.cc] unexpected pos ...``, ``basic_ios::clear: iostream
    error``). Caught only around writes, where any of them means the file was not written."""
    try:
        from safetensors import SafetensorError  # optional: the control loop runs without it

        return (OSError, SafetensorError, RuntimeError)
    except ImportError:  # pragma: no cover
        return (OSError, RuntimeError)


def io_reason(e: BaseException, path: str | Path | None = None) -> str:
    """A short reason for a failed write: the OS's words (``No space left on device``) or the first line, and
    the free space left where ``path`` is (or the error's file) when the disk may be full."""
    if isinstance(e, OSError) and e.strerror:
        return os_error_text(e if e.filename or path is None else OSError(e.errno, e.strerror, str(path)))
    first = str(e).splitlines()[0] if str(e) else type(e).__name__
    if isinstance(e, RuntimeError) and any(s in first for s in TORCH_WRITE_FAILURES):
        first = "torch could not write a file (is the disk full?)"
    if path is not None and ("space" in first or "full" in first):
        free = free_space(path)
        first += f"; {free} free there" if free else ""
    return first


def write_failure(what: str, final: Path, root: str | Path, e: BaseException, marker: str = MANIFEST_FILE
                  ) -> UserError:
    """The one-line error of a checkpoint that could not be written, naming the last intact one."""
    last = latest_checkpoint(root, marker)
    return UserError(f"{what}: could not write checkpoint {final} ({io_reason(e, root)}); "
                     + (f"the last checkpoint {last} is intact" if last else "no earlier checkpoint exists"))


def write_checkpoint(root: str | Path, step: int, write: Callable[[Path], None], *, keep: int, what: str,
                     width: int = WIDTH) -> Path:
    """One process's whole save: ``write(tmp)`` fills the temporary directory, which is sealed, renamed to
    ``step_dir(root, step)`` and the checkpoints pruned to ``keep``. A failed write removes ``tmp`` and raises
    :func:`write_failure`'s UserError (the earlier checkpoints are untouched). Returns the checkpoint's path."""
    final = step_dir(root, step, width)
    tmp = begin_checkpoint(root, step, width)
    try:
        write(tmp)
        seal_checkpoint(tmp, final)
    except (*io_errors(), UserError) as e:
        shutil.rmtree(tmp, ignore_errors=True)
        raise write_failure(what, final, root, e) from None
    prune_checkpoints(root, keep)
    return final
