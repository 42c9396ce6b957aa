"""Config resolution for every command: defaults < YAML file < command-line flags.

Config classes are dataclasses declared with :func:`rl_core.infra.config.option`. This module
turns one into argparse flags (both ``--output_dir`` and ``--output-dir`` spellings,
nested sections as ``--section.field``), reads YAML, checks keys and types, and builds
the typed instance. Every user mistake becomes a :class:`ConfigError` with a one-line
message that names the closest valid key.
"""

from __future__ import annotations

import argparse
import dataclasses
import difflib
import types
import typing
from pathlib import Path
from typing import Any, Literal, Union

from rl_core.infra.config import ConfigError, UserError, check_values
from rl_core.infra.runs import os_error_text

_MISSING = object()


# ---------------------------------------------------------------------------- types
def _field_types(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _is_optional(tp: Any) -> tuple[bool, Any]:
    """(True, inner) for Optional[inner] / inner | None."""
    origin = typing.get_origin(tp)
    if origin in (Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) < len(typing.get_args(tp)) and len(args) == 1:
            return True, args[0]
    return False, tp


def type_name(tp: Any) -> str:
    """Short human name of a field type, for help and errors."""
    optional, inner = _is_optional(tp)
    if optional:
        return f"{type_name(inner)} or null"
    origin = typing.get_origin(inner)
    if origin is Literal:
        return "one of " + "|".join(str(a) for a in typing.get_args(inner))
    if origin in (list, tuple):
        args = typing.get_args(inner)
        return f"list of {type_name(args[0]) if args else 'values'}"
    if dataclasses.is_dataclass(inner):
        return "section"
    return getattr(inner, "__name__", str(inner))


_TRUE = {"true", "yes", "1", "on"}
_FALSE = {"false", "no", "0", "off"}


def coerce(value: Any, tp: Any, key: str, from_cli: bool = False) -> Any:
    """Check (and, for command-line strings, parse) ``value`` as type ``tp``.

    YAML values must already have the right type (an int is accepted for a float);
    command-line values arrive as strings and are parsed. Raises ConfigError naming key.
    """
    def bad(expected: str | None = None) -> ConfigError:
        return ConfigError(f"{key}: expected {expected or type_name(tp)}, got {value!r}")

    optional, inner = _is_optional(tp)
    if from_cli and isinstance(value, list) and len(value) == 1:
        value = value[0]  # a list flag given one value (`--models a,b` or `--models null`): parsed as a string
    if value is None or (from_cli and isinstance(value, str) and value.lower() in ("none", "null")):
        if optional:
            return None
        raise bad()
    origin = typing.get_origin(inner)
    if origin is Literal:
        choices = typing.get_args(inner)
        if value in choices:
            return value
        if from_cli:
            for c in choices:
                if str(c) == value:
                    return c
        close = difflib.get_close_matches(str(value), [str(c) for c in choices], n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ConfigError(f"{key}: expected {type_name(inner)}, got {value!r}{hint}")
    if origin in (list, tuple):
        (elem,) = typing.get_args(inner)[:1] or (Any,)
        if from_cli and isinstance(value, str):
            value = [value]
        if from_cli and isinstance(value, list):  # `--models a b`, `--models a,b` or a mix: every part is one item
            value = [p.strip() for v in value for p in str(v).split(",") if p.strip()]
        if not isinstance(value, (list, tuple)):
            raise bad()
        return [coerce(v, elem, f"{key}[{i}]", from_cli) for i, v in enumerate(value)]
    if inner is Any:
        return value
    if inner is bool:
        if isinstance(value, bool):
            return value
        if from_cli and isinstance(value, str) and value.lower() in _TRUE | _FALSE:
            return value.lower() in _TRUE
        raise bad("true or false")
    if inner is int:
        if isinstance(value, bool):
            raise bad()
        if isinstance(value, int):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
        if from_cli and isinstance(value, str):
            try:
                f = float(value)
            except ValueError:
                raise bad() from None
            if f.is_integer():
                return int(f)
        raise bad()
    if inner is float:
        if isinstance(value, bool):
            raise bad()
        if isinstance(value, (int, float)):
            return float(value)
        # YAML 1.1 reads "1e-3" (no dot) as a string; accept numeric strings everywhere.
        if isinstance(value, str):
            try:
                return float(value)
            except ValueError:
                raise bad() from None
        raise bad()
    if inner is str:
        if isinstance(value, str):
            return value
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return str(value)
        raise bad()
    return value


# ------------------------------------------------------------------------ building
def _shown_key(prefix: str, key: Any) -> str:
    """``'prefix.key'`` for an error message; a key with a newline or another control character escaped, since
    errors are one line."""
    name = f"{prefix}{key}"
    return f"'{name}'" if name.isprintable() else repr(name)


def _closest(name: str, valid: list[str], prefix: str = "") -> str:
    close = difflib.get_close_matches(name, valid, n=1, cutoff=0.5)
    if close:
        return f"; did you mean '{prefix}{close[0]}'?"
    return f"; valid keys: {', '.join(sorted(valid))}"


def build_config(cls: type, data: dict[str, Any] | None, *, prefix: str = "", from_cli: bool = False) -> Any:
    """Build ``cls`` from a (possibly nested) dict, checking keys and types.

    Unknown keys are errors naming the closest valid key. Nested dataclass fields take a
    dict. ``__post_init__`` validation errors are re-raised as ConfigError.
    """
    data = dict(data or {})
    hints = _field_types(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        key_norm = key.replace("-", "_") if isinstance(key, str) else key
        if key_norm not in fields:
            raise ConfigError(f"unknown key {_shown_key(prefix, key)}{_closest(str(key_norm), list(fields), prefix)}")
        tp = hints[key_norm]
        _, inner = _is_optional(tp)
        if dataclasses.is_dataclass(inner):
            if value is None and _is_optional(tp)[0]:
                kwargs[key_norm] = None
                continue
            if dataclasses.is_dataclass(value):
                kwargs[key_norm] = value
                continue
            if not isinstance(value, dict):
                raise ConfigError(f"{prefix}{key}: expected a section (mapping), got {value!r}")
            # Start from the parent's default for this section (which may differ from the
            # section class's own defaults), then apply the given keys.
            f = fields[key_norm]
            base = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default  # type: ignore[misc]
            base_dict = dataclasses.asdict(base) if dataclasses.is_dataclass(base) else {}
            _check_keys(inner, value, f"{prefix}{key_norm}.")
            kwargs[key_norm] = build_config(inner, deep_merge(base_dict, value), prefix=f"{prefix}{key_norm}.",
                                            from_cli=from_cli)
        else:
            kwargs[key_norm] = coerce(value, tp, f"{prefix}{key_norm}", from_cli)
    try:
        check_values(cls, kwargs)  # finite floats, ints in range, declared bounds: before __post_init__ uses them
        return cls(**kwargs)
    except ConfigError as e:
        raise ConfigError(f"{prefix}{e}" if prefix else str(e)) from None


def _check_keys(cls: type, data: dict[str, Any], prefix: str) -> None:
    valid = [f.name for f in dataclasses.fields(cls) if f.init]
    for key in data:
        k = key.replace("-", "_") if isinstance(key, str) else key
        if k not in valid:
            raise ConfigError(f"unknown key {_shown_key(prefix, key)}{_closest(str(k), valid, prefix)}")


def load_yaml(path: str | Path) -> dict[str, Any]:
    """Read a YAML config file; missing files and syntax errors are one-line errors."""
    import yaml

    p = Path(path)
    try:
        p.stat()  # is_file() alone calls a file that may not be read "not found"
    except PermissionError as e:
        raise UserError(f"config file {p}: {os_error_text(e)}") from None
    except OSError:
        pass
    if not p.is_file():
        raise UserError(f"config file not found: {p}")
    try:
        data = yaml.safe_load(p.read_text())
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(e, "problem", None) or str(e).splitlines()[0]
        raise UserError(f"YAML syntax error in {p}{where}: {problem}") from None
    except UnicodeDecodeError:
        raise UserError(f"config file {p} is not UTF-8 text") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise UserError(f"config file {p} must hold a mapping of keys to values, got {type(data).__name__}")
    return data


def deep_merge(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    """Recursive dict merge; ``override`` wins."""
    out = dict(base)
    for k, v in override.items():
        k = k.replace("-", "_") if isinstance(k, str) else k
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = deep_merge(out[k], v)
        else:
            out[k] = v
    return out


def _normalise_keys(d: dict[str, Any]) -> dict[str, Any]:
    return {(k.replace("-", "_") if isinstance(k, str) else k): (_normalise_keys(v) if isinstance(v, dict) else v)
            for k, v in d.items()}


# ------------------------------------------------------------------------ argparse
def add_config_arguments(parser: argparse.ArgumentParser, cls: type, prefix: str = "", instance: Any = None) -> None:
    """Add one flag per field (``--a_b`` and ``--a-b``); nested sections as ``--sec.field``.

    ``instance`` supplies the defaults shown for a nested section (the parent's default).
    """
    hints = _field_types(cls)
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        tp = hints[f.name]
        _, inner = _is_optional(tp)
        name = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(inner):
            sub = f.default_factory() if f.default_factory is not dataclasses.MISSING else None  # type: ignore[misc]
            if instance is not None:
                sub = getattr(instance, f.name)
            add_config_arguments(parser, inner, prefix=f"{name}.", instance=sub)
            continue
        if instance is not None:
            default = getattr(instance, f.name)
        elif f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
            default = f.default_factory()  # type: ignore[misc]
        else:
            default = None
        help_text = f.metadata.get("help", "")
        shown = "null" if default is None else default
        if isinstance(shown, list):
            shown = ",".join(map(str, shown)) or "[]"
        flags = [f"--{name}"]
        if "_" in name:
            flags.append(f"--{name.replace('_', '-')}")
        kwargs: dict[str, Any] = dict(dest=f"cfg::{name}", default=argparse.SUPPRESS,
                                      help=f"{help_text} [{type_name(tp)}; default: {shown}]",
                                      metavar=name.split(".")[-1].upper())
        if inner is bool:
            # `--flag` alone means true; `--flag false` is also accepted.
            kwargs.update(nargs="?", const="true", metavar="BOOL")
        elif typing.get_origin(inner) in (list, tuple):
            kwargs.update(nargs="+")  # space-separated values (`--models a b`); commas are split too
        parser.add_argument(*flags, **kwargs)


def cli_overrides(ns: argparse.Namespace) -> dict[str, Any]:
    """The config values given on the command line, as a nested dict of strings."""
    out: dict[str, Any] = {}
    for dest, value in vars(ns).items():
        if not dest.startswith("cfg::"):
            continue
        parts = dest[len("cfg::"):].split(".")
        node = out
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = value
    return out


def resolve_config(cls: type, config_file: str | None, ns: argparse.Namespace) -> Any:
    """defaults < YAML file < command-line flags, with type checks on each layer."""
    file_data = _normalise_keys(load_yaml(config_file)) if config_file else {}
    # Check the file on its own first, so a type error names the file's value.
    build_config(cls, file_data)
    flags = cli_overrides(ns)
    # Flags are strings: coerce them against the field types, then merge over the file.
    parsed_flags = _parse_flag_strings(cls, flags)
    return build_config(cls, deep_merge(file_data, parsed_flags))


def _parse_flag_strings(cls: type, flags: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    hints = _field_types(cls)
    out: dict[str, Any] = {}
    for k, v in flags.items():
        tp = hints[k]
        _, inner = _is_optional(tp)
        if isinstance(v, dict) and dataclasses.is_dataclass(inner):
            out[k] = _parse_flag_strings(inner, v, prefix=f"{prefix}{k}.")
        else:
            out[k] = coerce(v, tp, f"--{prefix}{k}", from_cli=True)
    return out
