"""Typed configuration: the base every command's config is built from.

A config is a dataclass whose fields are declared with :func:`option`, which records the
default and a one-line help string once; the CLI builds ``--help``, the YAML loader and
the type checks from that single declaration. Validation lives in ``__post_init__`` and
raises :class:`ConfigError`; derived values are properties, so nothing rewrites a config
after it is built.

Stdlib only: this module is imported by every command and by the control loop.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import sys
from typing import Any

INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1  # what a torch/numpy integer holds: the default bounds of an int field
SEED_MAX = 2**32 - 1  # numpy's seeding takes [0, 2**32): the default bounds of every field named `seed`


class UserError(Exception):
    """An error the user can cause and fix (bad config, bad data, missing file).

    The CLI prints it as one line ``error: <message>`` and exits with code 2, without a
    traceback (unless ``--debug``).
    """


class ConfigError(UserError):
    """A config value or key is invalid."""


def option(default: Any, help: str, *, min: float | None = None, max: float | None = None,
           finite: bool = True, **metadata: Any) -> Any:
    """Declare a config field with its default and one-line help.

    ``min`` / ``max`` bound a numeric field (closed interval); every float must be finite unless
    ``finite=False``; an int without bounds must fit an int64. :func:`check_fields` (the CLI runs it on every
    config and section it builds) enforces them. Mutable defaults (lists, dicts, dataclass instances) are
    copied per instance.
    """
    md = {"help": help, **metadata}
    if min is not None:
        md["min"] = min
    if max is not None:
        md["max"] = max
    if not finite:
        md["finite"] = False
    if isinstance(default, (list, dict, set)) or dataclasses.is_dataclass(default):
        return dataclasses.field(default_factory=lambda: copy.deepcopy(default), metadata=md)
    return dataclasses.field(default=default, metadata=md)


def check(condition: bool, message: str) -> None:
    """Raise ConfigError(message) unless condition holds (for ``__post_init__``)."""
    if not condition:
        raise ConfigError(message)


def check_positive(cfg: Any, *names: str, allow_zero: bool = False) -> None:
    """Each named field must be > 0 (or >= 0 with allow_zero)."""
    for name in names:
        value = getattr(cfg, name)
        ok = value >= 0 if allow_zero else value > 0
        check(ok, f"{name} must be {'>= 0' if allow_zero else '> 0'}, got {value!r}")


def check_range(cfg: Any, name: str, lo: float, hi: float) -> None:
    """The named field must lie in the closed interval [lo, hi]."""
    value = getattr(cfg, name)
    check(lo <= value <= hi, f"{name} must be in [{lo}, {hi}], got {value!r}")


def check_fields(cfg: Any) -> None:
    """The generic numeric checks on every field of a built config (see :func:`check_values`)."""
    check_values(type(cfg), {f.name: getattr(cfg, f.name, None) for f in dataclasses.fields(cfg)})


def check_values(cls: type, values: dict[str, Any]) -> None:
    """The generic numeric checks on the values a config class is about to be built from (before its
    ``__post_init__``, which may then rely on them): every float (and each float of a list) finite unless the
    field says ``finite=False``, every number within the field's ``min``/``max``, every int within int64 when
    the field gives no bounds (a ``seed`` within [0, 2**32 - 1]). Nested sections are configs of their own,
    checked when they are built.

    Outside these a value fails deep inside torch with a traceback (an int beyond int64, an lr beyond
    float32), or runs without a single usable step (``dpo --beta inf``)."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for key, value in values.items():
        if key not in fields:
            continue
        items = value if isinstance(value, (list, tuple)) else [value]
        md = fields[key].metadata
        if key == "seed" and "min" not in md and "max" not in md:
            md = {**md, "min": 0, "max": SEED_MAX}
        for i, v in enumerate(items):
            _check_number(key if items is not value else f"{key}[{i}]", v, md)


def _check_number(name: str, value: Any, md: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return
    lo, hi = md.get("min"), md.get("max")
    if isinstance(value, float):
        check(not math.isnan(value), f"{name} must be a number, got nan")
        check(math.isfinite(value) or not md.get("finite", True), f"{name} must be finite, got {value!r}")
    elif lo is None and hi is None:
        check(INT64_MIN <= value <= INT64_MAX, f"{name} must fit a 64-bit integer, got {value!r}")
    if lo is not None and hi is not None:
        check(lo <= value <= hi, f"{name} must be in [{lo}, {hi}], got {value!r}")
    elif lo is not None:
        check(value >= lo, f"{name} must be >= {lo}, got {value!r}")
    elif hi is not None:
        check(value <= hi, f"{name} must be <= {hi}, got {value!r}")


def to_dict(cfg: Any) -> dict[str, Any]:
    """Plain nested dict of a config (for printing and saving as YAML)."""
    return dataclasses.asdict(cfg)


def paired_default(cfg: Any, name: str, partner: str) -> Any:
    """``cfg.<name>``, except that its DEFAULT holds only while ``cfg.<partner>`` is at its default too: a default
    held-out file belongs to the default training file (the embedded task's), so a user who gives their own
    ``train_data`` gets no evaluation on the task's data (``None``) unless they name ``eval_data`` themselves."""
    defaults = {f.name: f.default for f in dataclasses.fields(cfg)}
    value = getattr(cfg, name)
    if value is not None and value == defaults[name] and getattr(cfg, partner) != defaults[partner]:
        print(f"note: {name}: none (its default {value} goes with the default {partner} only)",
              file=sys.stderr, flush=True)
        return None
    return value
