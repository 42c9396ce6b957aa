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
from typing import Any


class UserError(Exception):
    """An error the user can cause and fix (bad config, bad data, missing file).

    The CLI prints it as one line ``error: <message>`` and exits with code 2, without a
    traceback (unless ``--debug``).
    """


class ConfigError(UserError):
    """A config value or key is invalid."""


def option(default: Any, help: str, **metadata: Any) -> Any:
    """Declare a config field with its default and one-line help.

    Mutable defaults (lists, dicts, dataclass instances) are copied per instance.
    """
    md = {"help": help, **metadata}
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


def to_dict(cfg: Any) -> dict[str, Any]:
    """Plain nested dict of a config (for printing and saving as YAML)."""
    return dataclasses.asdict(cfg)
