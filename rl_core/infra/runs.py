"""Run directories: refuse to clobber, one run per directory, save the resolved config, log metrics, write
atomically.

Shared by `rlhf control` and every language-model stage. This is I/O plumbing, kept
apart from the math modules (which import only torch).

An output directory is guarded three ways (docs/reliability.md):

* **one run at a time**: the run holds an exclusive ``flock`` on ``output_dir/.lock`` (which names its PID) for
  as long as it runs; a second run is refused in one line naming the holder. The kernel drops the lock when the
  holder dies, however it dies, so a stale ``.lock`` left by a killed run is simply taken over. Under
  ``accelerate launch`` only the main process takes it; a launcher that takes it and then starts the launched
  processes passes it on through the environment (:data:`LOCKS_ENV`).
* **nothing that is an input is deleted**: every config field whose value is an existing path (model,
  reference, reward model, data) and the config file itself must lie outside ``output_dir`` when ``--overwrite``
  would replace it, and no input may BE ``output_dir`` whatever the mode (the run writes there).
* **``--overwrite`` is undoable until the new run has started**: the old run is moved aside into
  ``output_dir/.overwritten-run`` and deleted only when the new run logs its first metrics row (or ends
  cleanly); a new run that fails before that gets the old one back (:func:`end_runs`), and a run killed in
  between gets it back at the next start in that directory.
"""

from __future__ import annotations

import errno
import json
import math
import os
import re
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Any

from rl_core.infra.config import UserError, to_dict

CONFIG_FILE = "config.yaml"
METRICS_FILE = "metrics.jsonl"
SUMMARY_FILE = "summary.json"
LOCK_FILE = ".lock"
INPUTS_FILE = "inputs.json"  # size and checksum of the files the run reads, checked by --resume
ASIDE_DIR = ".overwritten-run"  # the run --overwrite replaces, until the new one has started
_ASIDE_PARTIAL = ".overwritten-run.partial"  # being filled: a kill part-way leaves it, restored at next start
LOCKS_ENV = "RLHF_OUTPUT_DIR_LOCKS"  # JSON {output dir: pid}: the locks a launcher holds for the processes it starts
_NOT_RUN = {CONFIG_FILE, LOCK_FILE, INPUTS_FILE}

_held: dict[str, int] = {}  # resolved output dir -> fd of its flock'ed .lock, held by this process
_pending: set[Path] = set()  # resolved output dirs whose old run this process moved aside
_pending_inputs: dict[Path, dict[str, Any]] = {}  # inputs.json of resumed runs, written once they have started


def holds_run(path: Path) -> bool:
    """A directory holds a run when it has anything beyond a saved config (and a lock file)."""
    return path.is_dir() and any(p.name not in _NOT_RUN for p in path.iterdir())


def prepare_output_dir(output_dir: str | Path, cfg: Any, *, overwrite: bool = False, resume: bool = False,
                       check_config: bool = True, inputs: dict[str, str | Path | None] | None = None,
                       record_inputs: bool = False, accept_changed_inputs: bool = False) -> Path:
    """Create and lock the output directory, refusing to mix runs or to destroy inputs.

    - no input path (every config field whose value is an existing path, plus ``inputs``, e.g. the config
      file) may be the output directory, nor, with ``overwrite``, lie inside it;
    - ``output_dir/.lock`` is taken (:func:`lock_output_dir`): a directory another live run holds is refused;
    - a directory that already holds a run is refused unless ``overwrite`` (move it aside, delete it once the
      new run has started) or ``resume`` (continue it: its saved config must match ``cfg``, unless
      ``check_config`` is False: `rlhf pipeline` re-runs the stages whose config changed);
    - with ``record_inputs``, the size and checksum of every input file are saved as ``inputs.json``, and a
      ``resume`` whose inputs have changed since is refused naming the changed file (unless
      ``accept_changed_inputs``: then the new fingerprints are recorded);
    - the resolved config is saved as ``config.yaml``.
    Nothing is moved or written before every check has passed.
    """
    out = Path(output_dir)
    try:
        if out.exists() and not out.is_dir():
            raise UserError(f"output_dir {out} exists and is not a directory")
    except OSError as e:  # a name too long, a directory above it that may not be read
        raise UserError(f"cannot create output_dir {out}: {os_error_text(e)}") from None
    if overwrite and resume:
        raise UserError("--overwrite and --resume are mutually exclusive")
    check_inputs_outside(out, cfg, inputs, overwrite=overwrite)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"cannot create output_dir {out}: {os_error_text(e)}") from None
    if lock_output_dir(out) == "inherited":
        # a launcher (`--accelerate_config`) prepared this directory and holds its lock for us: the checks,
        # and an --overwrite's moving aside, are done
        save_config(cfg, out / CONFIG_FILE)
        return out
    restore_aside(out)  # an --overwrite killed before its new run started: the old run comes back first
    prints = input_fingerprints(cfg, inputs) if record_inputs else None
    if holds_run(out):
        if resume:
            saved = out / CONFIG_FILE
            if saved.is_file() and check_config:
                diff = config_diff(load_config_dict(saved), to_dict(cfg))
                if diff:
                    raise UserError(f"--resume: the config differs from the one saved in {saved}: "
                                    + ", ".join(diff[:5]) + ("" if len(diff) <= 5 else f" (+{len(diff) - 5} more)"))
            if prints is not None and (out / INPUTS_FILE).is_file():
                change = inputs_change(_read_json(out / INPUTS_FILE).get("inputs", {}), prints)
                if change and not accept_changed_inputs:
                    raise UserError(f"--resume: {change} since the run started; resume on the changed input "
                                    "with --resume_changed_inputs, or start a new run")
                if change:
                    print(f"warning: --resume_changed_inputs: {change}; continuing on it", file=sys.stderr,
                          flush=True)
        elif overwrite:
            _move_aside(out)
        else:
            raise UserError(f"output_dir {out} already holds a run; pass --resume to continue it "
                            "or --overwrite to replace it")
    if prints is not None:
        record = {"format": "rlhf.inputs/1", "inputs": prints}
        if resume and (out / INPUTS_FILE).is_file():
            # a resume on accepted changes records them once it has started: one that fails first changes nothing
            _pending_inputs[out.resolve()] = record
        else:
            write_json(out / INPUTS_FILE, record)
    save_config(cfg, out / CONFIG_FILE)
    return out


# ----------------------------------------------------------------------------- what a run reads, fingerprinted
# In an input that is itself a run directory (a model trained by an earlier stage) only the model counts
_RUN_PARTS = {CONFIG_FILE, LOCK_FILE, INPUTS_FILE, METRICS_FILE, SUMMARY_FILE, "checkpoints", "tensorboard", "models",
              ASIDE_DIR, _ASIDE_PARTIAL}


def input_files(path: str | Path, depth: int = 3) -> list[Path]:
    """The files an input path stands for: the file itself, or a directory's files (a model's weights,
    config and tokenizer; a saved data set's shards), without the parts of a run directory that are not the
    model (checkpoints, metrics, ...) and without hidden files."""
    p = Path(path)
    if p.is_file():
        return [p]
    found: list[Path] = []
    if depth <= 0 or not p.is_dir():
        return found
    for q in sorted(p.iterdir()):
        if q.name.startswith(".") or q.name in _RUN_PARTS:
            continue
        found += [q] if q.is_file() else input_files(q, depth - 1)
    return found


def input_fingerprints(cfg: Any, inputs: dict[str, str | Path | None] | None = None) -> dict[str, Any]:
    """``{field: {"path": value, "files": {relative path: {"size", "xxh3_128"}}}}`` of every input path."""
    named = input_paths(cfg) + [(k, str(v)) for k, v in (inputs or {}).items() if v and _exists(v)]
    prints: dict[str, Any] = {}
    for name, value in named:
        root = Path(value)
        files = {}
        for f in input_files(root):
            try:
                files[str(f.relative_to(root)) if f != root else f.name] = file_entry(f)
            except OSError as e:
                raise UserError(f"{name} {value}: cannot read {f}: {os_error_text(e)}") from None
        prints[name] = {"path": value, "files": files}
    return prints


def inputs_change(saved: dict[str, Any], now: dict[str, Any]) -> str | None:
    """What changed between two :func:`input_fingerprints` (the first difference, naming the file), or None."""
    for name, before in saved.items():
        after = now.get(name)
        if after is None:
            return f"{name} {before.get('path')} is gone"
        root = Path(after["path"])
        old, new = before.get("files", {}), after["files"]
        for rel, want in old.items():
            path = root / rel if root.is_dir() else root
            got = new.get(rel)
            if got is None:
                return f"{name}: {path} is gone"
            if got["size"] != want["size"]:
                return f"{name}: {path} changed ({want['size']} -> {got['size']} bytes)"
            # recorded with today's checksum: compare the two; by an earlier version (sha256): hash the file again
            if not (got[DIGEST] == want[DIGEST] if DIGEST in want else same_content(path, want)):
                return f"{name}: {path} changed (same size, different content)"
        for rel in sorted(set(new) - set(old)):
            return f"{name}: {root / rel} is new"
    return None


def _read_json(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(Path(path).read_text())
        return data if isinstance(data, dict) else {}
    except (OSError, ValueError):
        return {}


# ----------------------------------------------------------------------------- inputs are never destroyed
def input_paths(cfg: Any, prefix: str = "") -> list[tuple[str, str]]:
    """``(field, value)`` for every field of ``cfg`` (nested sections and lists included) whose value names an
    existing file or directory; ``output_dir`` fields are the outputs, not inputs."""
    import dataclasses

    found: list[tuple[str, str]] = []
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name, None)
        name = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(value):
            found += input_paths(value, f"{name}.")
            continue
        if f.name == "output_dir":
            continue
        for v in value if isinstance(value, (list, tuple)) else [value]:
            if isinstance(v, (str, Path)) and str(v).strip() and _exists(v):
                found.append((name, str(v)))
    return found


def _exists(path: str | Path) -> bool:
    try:
        return os.path.exists(path)
    except (ValueError, OSError):  # a NUL byte, a name too long: not a path
        return False


def _within(path: Path, root: Path) -> bool:
    return path == root or root in path.parents


def check_inputs_outside(out: Path, cfg: Any, inputs: dict[str, str | Path | None] | None = None, *,
                         overwrite: bool = False) -> None:
    """Refuse (one line) an input path that IS ``out`` (the run writes there), or, when ``overwrite`` would
    replace ``out``, one that lies inside it."""
    root = out.resolve()
    named = input_paths(cfg) + [(k, str(v)) for k, v in (inputs or {}).items() if v and _exists(v)]
    for name, value in named:
        p = Path(value).resolve()
        if p == root:
            raise UserError(f"{name} {value} is the output_dir: the run would write over it; choose another "
                            "output_dir")
        if overwrite and _within(p, root):
            raise UserError(f"--overwrite would delete {name} {value}: it lies inside output_dir {out}; choose "
                            "another output_dir or move it out first")


# ----------------------------------------------------------------------------- one run per output directory
def lock_output_dir(out: str | Path) -> str:
    """Take the exclusive lock ``out/.lock`` for this process, until :func:`release_output_dirs` or exit.

    Returns ``"taken"``, ``"held"`` (this process already holds it: the pipeline's stages, tests that run
    several commands in one process) or ``"inherited"`` (held by the launcher that started this process,
    :data:`LOCKS_ENV`). Raises UserError naming the holder's PID when another run holds it.

    ``flock`` locks belong to the open file, so the kernel releases them when the holder exits or is killed:
    a ``.lock`` file left behind by a dead run is stale and is simply locked again. Where the file system
    offers no ``flock`` (some network file systems) the PID in the file decides: a live process holds it.
    """
    out = Path(out)
    key = str(out.resolve())
    if key in _held:
        return "held"
    path = out / LOCK_FILE
    while True:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            raise UserError(f"cannot lock output_dir {out} ({path}: {os_error_text(e)})") from None
        try:
            holder = _flock_or_holder(fd)
        except BaseException:
            os.close(fd)
            raise
        if holder is not None:
            os.close(fd)
            if holder in _inherited_pids(key):
                return "inherited"
            raise UserError(f"output_dir {out} is in use by another run (pid {holder}, see {path}); wait for it "
                            "to finish or stop it, or choose another output_dir")
        # the holder may have released and unlinked the file between our open and our flock: lock the new one
        try:
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
    except OSError:  # a full disk: the lock holds all the same, only the PID it shows is missing
        pass
    _held[key] = fd
    _set_env_locks({**_env_locks(), key: os.getpid()})
    return "taken"


def _flock_or_holder(fd: int) -> int | str | None:
    """Lock ``fd`` (None) or return who holds it: a PID, or '?' when the file does not say."""
    import fcntl

    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return None
    except BlockingIOError:
        return _pid_in(fd) or "?"
    except OSError as e:
        if e.errno not in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL):
            raise
    pid = _pid_in(fd)  # no flock here: a live PID in the file holds the directory
    return pid if pid and pid != os.getpid() and _alive(pid) else None


def _pid_in(fd: int) -> int | None:
    try:
        text = os.pread(fd, 64, 0).decode(errors="replace").strip()
        return int(text) if text.isdigit() else None
    except OSError:
        return None


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    return True


def _env_locks() -> dict[str, int]:
    """The locks held by this process and the processes that started it ({output dir: pid})."""
    try:
        locks = json.loads(os.environ.get(LOCKS_ENV, "") or "{}")
        return {str(k): int(v) for k, v in locks.items()} if isinstance(locks, dict) else {}
    except (ValueError, TypeError):
        return {}


def _set_env_locks(locks: dict[str, int]) -> None:
    if locks:
        os.environ[LOCKS_ENV] = json.dumps(locks)
    else:
        os.environ.pop(LOCKS_ENV, None)


def _inherited_pids(key: str) -> set[int]:
    pid = _env_locks().get(key)
    return {pid} if pid is not None and pid != os.getpid() else set()


def release_output_dirs() -> None:
    """Release every output-directory lock this process holds (and remove the lock files)."""
    for key, fd in list(_held.items()):
        try:
            os.unlink(Path(key) / LOCK_FILE)  # first, so a run waiting on the old file sees it go
        except OSError:
            pass
        os.close(fd)
        del _held[key]
    _set_env_locks({k: v for k, v in _env_locks().items() if v != os.getpid()})


# ----------------------------------------------------------------------------- --overwrite, undoable
def _move_aside(out: Path) -> None:
    """Move everything in ``out`` (but its lock) into ``out/.overwritten-run``: renames, so no space is needed
    and nothing is copied; the partial directory is renamed into place only once it holds everything."""
    partial = out / _ASIDE_PARTIAL
    partial.mkdir()
    for p in list(out.iterdir()):
        if p.name not in (LOCK_FILE, _ASIDE_PARTIAL):
            os.rename(p, partial / p.name)
    os.rename(partial, out / ASIDE_DIR)
    _pending.add(out.resolve())


def restore_aside(out: Path) -> bool:
    """Put back a run that an interrupted ``--overwrite`` moved aside (the new run never started: its files
    go). True when there was one."""
    aside, partial = out / ASIDE_DIR, out / _ASIDE_PARTIAL
    if aside.is_dir():
        for p in list(out.iterdir()):  # what the new run wrote before it failed (config.yaml, tensorboard/)
            if p.name not in (LOCK_FILE, ASIDE_DIR, _ASIDE_PARTIAL):
                shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
        src = aside
    elif partial.is_dir():  # killed while moving: the rest of the old run is still in place
        src = partial
    else:
        return False
    for p in list(src.iterdir()):
        os.rename(p, out / p.name)
    src.rmdir()
    _pending.discard(out.resolve())
    return True


def run_started(run_dir: str | Path) -> None:
    """The run writing ``run_dir`` has started cleanly (it logged its first row): the run an ``--overwrite``
    of ``run_dir`` or of a directory above it (the pipeline's) moved aside is deleted now."""
    d = Path(run_dir).resolve()
    _write_pending_inputs(lambda out: _within(d, out))
    for out in _pending | {Path(k) for k in _env_locks()}:
        if _within(d, out) and (out / ASIDE_DIR).is_dir():
            shutil.rmtree(out / ASIDE_DIR, ignore_errors=True)
            _pending.discard(out)


def _write_pending_inputs(which: Any) -> None:
    for out in [o for o in _pending_inputs if which(o)]:
        record = _pending_inputs.pop(out)
        if (out / INPUTS_FILE).is_file():
            write_json(out / INPUTS_FILE, record)


def end_runs(ok: bool) -> str:
    """At the end of a command: the old runs its ``--overwrite`` moved aside are deleted (``ok``) or, when
    the new run failed before it started, put back; then the output-directory locks are released. Returns what
    a failure's error line should add ('' when nothing was put back)."""
    restored = []
    _write_pending_inputs(lambda out: ok)
    _pending_inputs.clear()
    for out in list(_pending):
        if (out / ASIDE_DIR).is_dir():
            try:
                if ok:
                    shutil.rmtree(out / ASIDE_DIR, ignore_errors=True)
                elif restore_aside(out):
                    restored.append(str(out))
            except OSError:
                pass  # left aside: the next run in that directory restores it
        _pending.discard(out)
    release_output_dirs()
    return f" (the previous run in {', '.join(restored)} is back in place)" if restored else ""


# ----------------------------------------------------------------------------- OS errors in one line
def os_error_text(e: OSError) -> str:
    """``strerror`` plus what helps: the free space for a full disk, a hint for a permission error."""
    reason = e.strerror or str(e) or type(e).__name__
    if e.errno in (errno.ENOSPC, errno.EDQUOT):
        free = free_space(e.filename)
        if free is not None:
            reason += f"; {free} free there"
    elif e.errno in (errno.EACCES, errno.EPERM):
        reason += f" (user {_user()} may not access it)"
    return reason


def os_error_line(e: OSError) -> str:
    """A whole one-line message for an OSError the CLI did not expect: the file, what went wrong."""
    where = " -> ".join(str(f) for f in (e.filename, e.filename2) if f)
    if e.errno in (errno.ENOSPC, errno.EDQUOT, errno.EROFS):
        return f"could not write {where or 'a file'}: {os_error_text(e)}"
    return f"{where}: {os_error_text(e)}" if where else os_error_text(e)


# what torch.save's RuntimeError says when the file could not be written (a full disk)
TORCH_WRITE_FAILURES = ("inline_container", "unexpected pos", "iostream error", "PytorchStreamWriter")


def file_error_line(e: BaseException) -> str | None:
    """One line for a file error that is not an OSError, or None for any other exception: safetensors'
    SafetensorError (a damaged file read, or a full disk while writing one) and torch.save's RuntimeError on a
    failed write. The places that read or write name the file themselves; this is the CLI's last resort."""
    first = str(e).splitlines()[0] if str(e) else type(e).__name__
    if type(e).__name__ == "SafetensorError":
        if "serializ" in first and "deserializ" not in first:
            return f"could not write a safetensors file ({first})"
        return f"a safetensors file is damaged or is not one ({first})"
    if isinstance(e, RuntimeError) and any(s in first for s in TORCH_WRITE_FAILURES):
        return "torch could not write a file (is the disk full?)"
    return None


def free_space(path: str | Path | None) -> str | None:
    """Free space on the file system holding ``path`` (its nearest existing parent), e.g. '12.3 MiB'."""
    p = Path(path or ".").absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    try:
        free = shutil.disk_usage(p).free
    except OSError:
        return None
    for unit in ("bytes", "KiB", "MiB", "GiB"):
        if free < 1024 or unit == "GiB":
            return f"{free} bytes" if unit == "bytes" else f"{free:.1f} {unit}"
        free /= 1024
    return None


def _user() -> str:
    try:
        import pwd

        return pwd.getpwuid(os.geteuid()).pw_name
    except (ImportError, KeyError, OSError):
        return str(os.geteuid()) if hasattr(os, "geteuid") else "?"


def config_yaml(cfg: Any) -> str:
    import yaml

    return yaml.safe_dump(to_dict(cfg), sort_keys=False, default_flow_style=False)


def save_config(cfg: Any, path: Path) -> None:
    atomic_write_text(path, config_yaml(cfg))


def load_config_dict(path: Path) -> dict[str, Any]:
    import yaml

    return yaml.safe_load(path.read_text()) or {}


def config_diff(a: dict[str, Any], b: dict[str, Any], prefix: str = "") -> list[str]:
    """Keys whose values differ between two nested config dicts, as 'key: old -> new'."""
    out = []
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k), b.get(k)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += config_diff(va, vb, f"{prefix}{k}.")
        elif va != vb:
            out.append(f"{prefix}{k}: {va!r} -> {vb!r}")
    return out


def atomic_write_text(path: Path, text: str) -> None:
    """Write via a temporary file in the same directory and rename, so a crash or a
    full disk never leaves a half-written file in place of a good one."""
    path = Path(path)
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        if tmp is not None:
            Path(tmp).unlink(missing_ok=True)
        e.filename = e.filename or str(path)
        raise UserError(f"could not write {path}: {os_error_text(e)}") from None


# atomic_write_text's temporary files: ".NAME." + mkstemp's 8 random characters + ".tmp"
_PARTIAL_WRITE = re.compile(r"^\..+\.[A-Za-z0-9_]{8}\.tmp$")


def discard_partial_writes(root: str | Path) -> None:
    """Remove the temporary files :func:`atomic_write_text` leaves under ``root`` when the process is killed
    between writing and renaming (a SIGKILL while a PPO evaluation wrote its samples left
    ``eval/.step-0000002.jsonl.squsacos.tmp``). Call it at a run's start, while nothing else writes there; the
    files they would have replaced are whole, or absent."""
    root = Path(root)
    for p in root.rglob("*.tmp") if root.is_dir() else []:
        if _PARTIAL_WRITE.match(p.name) and p.is_file():
            p.unlink(missing_ok=True)


def write_json(path: Path, data: Any) -> None:
    atomic_write_text(path, json.dumps(_jsonable(data), indent=2, sort_keys=False) + "\n")


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None if math.isnan(x) else (1e308 if x > 0 else -1e308)
    if hasattr(x, "item") and callable(x.item):
        return _jsonable(x.item())
    if isinstance(x, Path):
        return str(x)
    return x


class MetricsLogger:
    """Appends one JSON object per logged step to ``metrics.jsonl``; mirrors to
    TensorBoard when it is installed and ``tensorboard=True``.

    On resume, lines past ``truncate_after_step`` (written after the checkpoint being
    resumed from, by the run that was killed) are dropped, so the file ends up equal to
    an uninterrupted run's.
    """

    def __init__(self, output_dir: str | Path, *, tensorboard: bool = False, truncate_after_step: int | None = None,
                 enabled: bool = True, keep_rows: int | None = None):
        self.path = Path(output_dir) / METRICS_FILE
        self.enabled = enabled
        self.rows = 0  # rows in the file: a checkpoint records it, so a resume keeps exactly those (keep_rows)
        self._pending: str | None = None  # the truncated file, written with the first new row (see below)
        self._started = False  # the first row says the run has started cleanly (run_started)
        self._tb = None
        if not enabled:
            return
        if truncate_after_step is not None and self.path.exists():
            keep = [ln for ln in self.path.read_text().splitlines()
                    if ln.strip() and _step_of(ln) is not None and _step_of(ln) <= truncate_after_step]
            # rows logged at the checkpoint's own step but after it was written (a final evaluation)
            # are dropped too: the resumed run writes them again
            keep = keep if keep_rows is None else keep[:keep_rows]
            text = "".join(k + "\n" for k in keep)
            # Written only once the resumed run logs (or closes): a resume that fails first (bad data, a
            # missing model) leaves the file exactly as it was.
            if text != self.path.read_text():
                self._pending = text
            self.rows = len(keep)
        elif truncate_after_step is None and self.path.exists():
            self._pending = ""  # a fresh run: the old rows go, once this run writes its first
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self._tb = SummaryWriter(str(Path(output_dir) / "tensorboard"))
            except Exception:  # tensorboard not installed: jsonl only
                self._tb = None

    def log(self, metrics: dict[str, Any], step: int) -> None:
        if not self.enabled:
            return
        row = {"step": int(step), **{k: _jsonable(v) for k, v in metrics.items()}}
        if not self._started:
            self._started = True
            run_started(self.path.parent)
        self._apply_pending()
        with open(self.path, "a") as f:
            f.write(json.dumps(row) + "\n")
        self.rows += 1
        if self._tb is not None:
            for k, v in row.items():
                if k != "step" and isinstance(v, (int, float)):
                    self._tb.add_scalar(k, v, step)

    def _apply_pending(self) -> None:
        if self._pending is not None:
            atomic_write_text(self.path, self._pending)
            self._pending = None

    def close(self) -> None:
        if self.enabled:
            self._apply_pending()
        if self._tb is not None:
            self._tb.close()


def _step_of(line: str) -> int | None:
    try:
        return int(json.loads(line).get("step"))
    except (ValueError, TypeError, AttributeError):
        return None


def read_metrics(path: str | Path) -> list[dict[str, Any]]:
    """All rows of a metrics.jsonl file (missing file: empty list)."""
    p = Path(path)
    if p.is_dir():
        p = p / METRICS_FILE
    if not p.exists():
        return []
    return [json.loads(ln) for ln in p.read_text().splitlines() if ln.strip()]




# ----------------------------------------------------------------------------- checkpoint manifests
MANIFEST_FILE = "manifest.json"


DIGEST = "xxh3_128"  # the checksum new manifests and input fingerprints record


def file_digest(path: Path, algo: str = DIGEST) -> str:
    """Hex checksum of a file's bytes. ``xxh3_128`` (xxHash, already installed with ``datasets``) by default:
    it detects truncated and damaged files as well as sha256 does, and hashes several times faster (about 4 GB/s
    against 0.7 on this project's CPU), which matters for a 135M model's 1.6 GB checkpoint. It is not meant to
    detect tampering. ``sha256`` reads manifests and fingerprints written before (their entries name it)."""
    if algo == "sha256":
        import hashlib

        h: Any = hashlib.sha256()
    elif algo == "xxh3_128":
        import xxhash

        h = xxhash.xxh3_128()
    else:
        raise ValueError(f"unknown checksum {algo!r}")
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            h.update(block)
    return h.hexdigest()


def file_entry(path: Path) -> dict[str, Any]:
    """``{"size", "xxh3_128"}`` of one file, as manifests and input fingerprints record it."""
    return {"size": path.stat().st_size, DIGEST: file_digest(path)}


def same_content(path: Path, want: dict[str, Any]) -> bool:
    """Whether ``path``'s bytes match a recorded entry's checksum (whichever of DIGEST and sha256 it names)."""
    algo = DIGEST if DIGEST in want else "sha256"
    return file_digest(path, algo) == want[algo]


def write_manifest(manifest: Path, files: list[Path] | None = None) -> None:
    """Record the size and checksum (:func:`file_entry`) of ``files`` (default: every file under the manifest's directory) in
    ``manifest``, written atomically and LAST: a checkpoint whose manifest is missing or disagrees with its
    files is incomplete or damaged (:func:`manifest_problem`)."""
    manifest = Path(manifest)
    root = manifest.parent
    if files is None:
        files = [p for p in sorted(root.rglob("*")) if p.is_file() and p != manifest]
    entries = {str(p.relative_to(root)): file_entry(p) for p in files}
    write_json(manifest, {"format": "rlhf.manifest/2", "files": entries})


def manifest_problem(manifest: Path) -> str | None:
    """Why the files named by ``manifest`` are not exactly as written (missing manifest, missing file, size or
    checksum mismatch), or None when they all are."""
    manifest = Path(manifest)
    try:
        entries = json.loads(manifest.read_text())["files"]
    except FileNotFoundError:
        return f"no {manifest.name} (incomplete)"
    except (OSError, ValueError, KeyError, TypeError) as e:
        return f"unreadable {manifest.name} ({type(e).__name__})"
    for rel, want in entries.items():
        p = manifest.parent / rel
        try:
            size = p.stat().st_size
        except OSError:
            return f"{rel} is missing"
        if size != want["size"]:
            return f"{rel} has {size} bytes, {want['size']} were written"
        if not same_content(p, want):
            return f"{rel} does not match its checksum"
    return None


# ----------------------------------------------------------------------------- stopping on SIGINT / SIGTERM
class StopRequested(KeyboardInterrupt):
    """A run stopped by SIGINT or SIGTERM (after saving a checkpoint at a step boundary, when it could).

    The CLI prints the message as one line and exits with ``exit_code`` = 128 + the signal number (130 for
    SIGINT, 143 for SIGTERM), the shell's convention. A KeyboardInterrupt, so ``except Exception`` does not
    swallow it.
    """

    def __init__(self, message: str, signum: int):
        super().__init__(message)
        self.signum = signum
        self.exit_code = 128 + signum


class StopSignals:
    """SIGINT/SIGTERM handlers that only record the request, so a training loop can finish its step,
    checkpoint and stop (``requested`` / ``signum``); a second signal stops at once (StopRequested).

    ``install()`` (main thread only; elsewhere a no-op) and ``restore()`` the previous handlers.
    """

    def __init__(self, what: str = "run"):
        self.what = what
        self.signum: int | None = None
        self._previous: dict[int, Any] = {}

    @property
    def requested(self) -> bool:
        return self.signum is not None

    @property
    def name(self) -> str:
        import signal

        return signal.Signals(self.signum).name if self.signum else ""

    def install(self) -> "StopSignals":
        import signal
        import threading

        if threading.current_thread() is threading.main_thread() and not self._previous:
            for s in (signal.SIGINT, signal.SIGTERM):
                self._previous[s] = signal.signal(s, self._handle)
        return self

    def restore(self) -> None:
        import signal

        for s, h in self._previous.items():
            signal.signal(s, h)
        self._previous.clear()

    def _handle(self, signum: int, frame: Any) -> None:
        import signal
        import sys

        if self.signum is not None:  # the second signal: stop now (checkpoints are atomic, nothing breaks)
            self.restore()
            raise StopRequested(f"{self.what}: stopped by a second {signal.Signals(signum).name} before the "
                                "checkpoint; resume from the last one with --resume", signum)
        self.signum = signum
        print(f"{self.what}: {signal.Signals(signum).name} received: saving a checkpoint at the end of this step, "
              "then stopping (send it again to stop at once)", file=sys.stderr, flush=True)
