"""Run directories: refuse to clobber, save the resolved config, log metrics, write atomically.

Shared by `rlhf control` and every language-model stage. This is I/O plumbing, kept
apart from the math modules (which import only torch).
"""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

from rl_core.infra.config import UserError, to_dict

CONFIG_FILE = "config.yaml"
METRICS_FILE = "metrics.jsonl"
SUMMARY_FILE = "summary.json"


def holds_run(path: Path) -> bool:
    """A directory holds a run when it has anything beyond a saved config."""
    return path.is_dir() and any(p.name != CONFIG_FILE for p in path.iterdir())


def prepare_output_dir(output_dir: str | Path, cfg: Any, *, overwrite: bool = False, resume: bool = False,
                       check_config: bool = True) -> Path:
    """Create the output directory, refusing to mix runs.

    - a directory that already holds a run is refused unless ``overwrite`` (delete it
      first) or ``resume`` (continue it: its saved config must match ``cfg``, unless
      ``check_config`` is False: `rlhf pipeline` re-runs the stages whose config changed);
    - the resolved config is saved as ``config.yaml``.
    Nothing is deleted or written before every check has passed.
    """
    out = Path(output_dir)
    if out.exists() and not out.is_dir():
        raise UserError(f"output_dir {out} exists and is not a directory")
    if overwrite and resume:
        raise UserError("--overwrite and --resume are mutually exclusive")
    if holds_run(out):
        if resume:
            saved = out / CONFIG_FILE
            if saved.is_file() and check_config:
                diff = config_diff(load_config_dict(saved), to_dict(cfg))
                if diff:
                    raise UserError(f"--resume: the config differs from the one saved in {saved}: "
                                    + ", ".join(diff[:5]) + ("" if len(diff) <= 5 else f" (+{len(diff) - 5} more)"))
        elif overwrite:
            shutil.rmtree(out)
        else:
            raise UserError(f"output_dir {out} already holds a run; pass --resume to continue it "
                            "or --overwrite to replace it")
    out.mkdir(parents=True, exist_ok=True)
    save_config(cfg, out / CONFIG_FILE)
    return out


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
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        Path(tmp).unlink(missing_ok=True)
        raise UserError(f"could not write {path}: {e.strerror or e}") from None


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


def _sha256(path: Path) -> str:
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_manifest(manifest: Path, files: list[Path] | None = None) -> None:
    """Record the size and sha256 of ``files`` (default: every file under the manifest's directory) in
    ``manifest``, written atomically and LAST: a checkpoint whose manifest is missing or disagrees with its
    files is incomplete or damaged (:func:`manifest_problem`)."""
    manifest = Path(manifest)
    root = manifest.parent
    if files is None:
        files = [p for p in sorted(root.rglob("*")) if p.is_file() and p != manifest]
    entries = {str(p.relative_to(root)): {"size": p.stat().st_size, "sha256": _sha256(p)} for p in files}
    write_json(manifest, {"format": "rlhf.manifest/1", "files": entries})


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
        if _sha256(p) != want["sha256"]:
            return f"{rel} does not match its sha256"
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
