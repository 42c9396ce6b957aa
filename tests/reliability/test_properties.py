"""Property-based tests (hypothesis): whatever the input, the config parser and the data loaders give either a
valid result or the documented one-line :class:`UserError` (``ConfigError``, ``DataError``) -- never another
exception.

Data: random JSON Lines files (valid rows, rows with missing / null / empty / wrongly typed fields, message
lists with bad roles, random JSON values, malformed lines, blank lines, non-UTF-8 bytes), random ``.json``
files, through the SFT, preference and prompt loaders, with and without ``skip_invalid`` and at random maximum
lengths and truncation modes. Config: random values for the REAL fields of every stage's config (their
``__post_init__`` checks included), random YAML text, random command lines. tests/cli/test_config.py holds the
two toy-config properties these extend.
"""

from __future__ import annotations

import argparse
import atexit
import dataclasses
import json
import math
import shutil
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from cli.config import build_config, load_yaml, resolve_config
from cli.main import COMMANDS, _import, build_parser, error_line
from rl_core.infra.config import ConfigError, UserError

# Every example's files go under one directory per test process, removed when it exits (the suite left 760
# directories in /tmp per run before).
_SCRATCH = Path(tempfile.mkdtemp(prefix="rlhf-prop-"))
atexit.register(shutil.rmtree, _SCRATCH, True)


def _scratch_dir() -> Path:
    return Path(tempfile.mkdtemp(dir=_SCRATCH))

SETTINGS = dict(deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
WORDS = ["the", "movie", "was", "great", "bad", ".", "i", "loved", "plot", "acting", "not", "zzz", ""]
FIELDS = ["prompt", "completion", "text", "messages", "chosen", "rejected", "margin", "p_chosen", "score", "extra"]


# ----------------------------------------------------------------------------- strategies
words = st.lists(st.sampled_from(WORDS), max_size=12).map(" ".join)
text = st.one_of(words, st.text(max_size=20))
message = st.fixed_dictionaries({"role": st.sampled_from(["user", "assistant", "system", "robot", ""]),
                                 "content": st.one_of(text, st.integers(), st.none())})
scalar = st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6), st.floats(allow_nan=True),
                   text)
json_value = st.recursive(scalar, lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=5), c,
                                                                                        max_size=3), max_leaves=6)
field_value = st.one_of(text, text, st.lists(message, max_size=3), json_value)
row = st.dictionaries(st.sampled_from(FIELDS), field_value, max_size=5)
good_sft = st.fixed_dictionaries({"prompt": words.filter(str.strip), "completion": words.filter(str.strip)})
good_pair = st.fixed_dictionaries({"prompt": words, "chosen": words.filter(str.strip),
                                   "rejected": words.filter(str.strip)})


def _line(obj_or_raw) -> str:
    if isinstance(obj_or_raw, str):
        return obj_or_raw  # a raw line: usually not JSON at all
    return json.dumps(obj_or_raw, allow_nan=True)


def lines_of(good) -> st.SearchStrategy[list]:
    return st.lists(st.one_of(good, good, row, json_value, st.text(max_size=15), st.just("")), max_size=8)


def _write(lines: list, suffix: str = ".jsonl") -> Path:
    d = _scratch_dir()
    p = d / f"data{suffix}"
    p.write_text("".join(_line(x).replace("\n", " ").replace("\r", " ") + "\n" for x in lines), encoding="utf-8")
    return p


def _one_line(e: BaseException, printed: bool = False) -> None:
    """A UserError whose message is one line (``printed``: once the CLI prints it, escaping what the input
    quoted, such as a command-line value holding a newline)."""
    assert isinstance(e, UserError), f"{type(e).__name__}: {e}"
    text = error_line(e) if printed else str(e)
    assert str(e) and "\n" not in text, repr(text)


@pytest.fixture(scope="module")
def tok():
    from rlhf.tasks.sentiment import build_tokenizer

    return build_tokenizer()


# ----------------------------------------------------------------------------- data loaders
@settings(max_examples=150, **SETTINGS)
@given(lines=lines_of(good_sft), skip=st.booleans(), max_length=st.integers(2, 24),
       truncation=st.sampled_from(["error", "drop", "truncate"]),
       fmt=st.sampled_from(["auto", "auto", "prompt_completion", "text", "messages"]), only_loss=st.booleans())
def test_lm_loader_gives_examples_or_a_data_error(tok, lines, skip, max_length, truncation, fmt, only_loss):
    from rlhf.data import build_lm_dataset

    path = _write(lines)
    try:
        examples, stats = build_lm_dataset(path, tok, format=fmt, max_length=max_length, truncation=truncation,
                                           completion_only_loss=only_loss, skip_invalid=skip)
    except Exception as e:  # noqa: BLE001 - the property: only UserError, one line
        _one_line(e)
        return
    assert examples and stats.examples == len(examples)
    assert stats.rows_read == sum(1 for x in lines if _line(x).replace("\r", " ").strip())
    assert stats.rows_invalid == 0 or skip
    for ex in examples:
        ids, mask = ex["input_ids"], ex["response_mask"]
        assert len(ids) == len(mask) <= max_length
        assert sum(mask[1:]) > 0 and set(mask) <= {0, 1}
        assert all(isinstance(i, int) and 0 <= i < len(tok) for i in ids)


@settings(max_examples=150, **SETTINGS)
@given(lines=lines_of(good_pair), skip=st.booleans(), max_length=st.integers(2, 32),
       truncation=st.sampled_from(["error", "drop", "truncate"]))
def test_preference_loader_gives_pairs_or_a_data_error(tok, lines, skip, max_length, truncation):
    from rlhf.commands.preferences import build_preference_dataset

    path = _write(lines)
    try:
        examples, stats = build_preference_dataset(path, tok, max_length=max_length, truncation=truncation,
                                                   skip_invalid=skip, verbose=False)
    except Exception as e:  # noqa: BLE001
        _one_line(e)
        return
    assert examples
    for ex in examples:
        p, c, r = ex["prompt_ids"], ex["chosen_ids"], ex["rejected_ids"]
        assert len(p) + max(len(c), len(r)) <= max_length
        assert c and r


@settings(max_examples=100, **SETTINGS)
@given(lines=lines_of(st.fixed_dictionaries({"prompt": words})), skip=st.booleans())
def test_prompt_loader_gives_prompts_or_a_data_error(tok, lines, skip):
    from rlhf.commands.ppo import load_prompts

    path = _write(lines)
    try:
        prompts = load_prompts(str(path), tok, split="train", skip_invalid=skip)
    except Exception as e:  # noqa: BLE001
        _one_line(e)
        return
    assert prompts and all(isinstance(p, str) and p.strip() for p in prompts)


@settings(max_examples=100, **SETTINGS)
@given(value=json_value, fields=st.dictionaries(st.sampled_from(FIELDS), st.sampled_from(
    ["text", "messages", "text_or_messages", "int", "float", "bool", "any"]), min_size=1, max_size=3))
def test_json_file_of_any_shape_loads_rows_or_a_data_error(value, fields):
    from rlhf.data import load_rows

    d = _scratch_dir()
    p = d / "data.json"
    p.write_text(json.dumps(value, allow_nan=True))
    try:
        rows = load_rows(p, fields=fields)
    except Exception as e:  # noqa: BLE001
        _one_line(e)
        return
    assert len(rows) == len(rows.where) and all(set(r) <= set(fields) for r in rows.rows)


@settings(max_examples=60, **SETTINGS)
@given(raw=st.binary(max_size=64))
def test_arbitrary_bytes_are_a_data_error_or_rows(raw):
    from rlhf.data import load_rows

    d = _scratch_dir()
    p = d / "data.jsonl"
    p.write_bytes(raw)
    try:
        load_rows(p, fields={"prompt": "text"}, skip_invalid=True)
    except Exception as e:  # noqa: BLE001
        _one_line(e)


# ----------------------------------------------------------------------------- config
STAGES = ["sft", "pretrain", "reward", "dpo", "ppo", "control", "preferences", "evaluate", "task"]


def _fields(name: str) -> list[str]:
    cls = _import(COMMANDS[name].config)
    return [f.name for f in dataclasses.fields(cls)]


values = st.one_of(st.none(), st.booleans(), st.integers(-3, 3), st.integers(-10**12, 10**12),
                   st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8),
                   st.sampled_from(["0", "1e-3", "-1", "nan", "inf", "ppo", "grpo", "sigmoid", "k3", "fp32", "skip"]),
                   st.lists(st.integers(-2, 64), max_size=3), st.dictionaries(st.text(max_size=4), st.integers(),
                                                                              max_size=2))


@settings(max_examples=300, **SETTINGS)
@given(data=st.data(), name=st.sampled_from(STAGES))
def test_real_stage_configs_build_or_raise_config_error(data, name):
    cls = _import(COMMANDS[name].config)
    keys = st.sampled_from(_fields(name) + ["lrr", "batch-size", "output-dir"])
    mapping = data.draw(st.dictionaries(keys, values, max_size=6))
    try:
        cfg = build_config(cls, mapping)
    except Exception as e:  # noqa: BLE001
        assert isinstance(e, ConfigError), f"{type(e).__name__}: {e} for {mapping}"
        assert "\n" not in str(e)
        return
    assert isinstance(cfg, cls)
    for name_ in ("lr", "beta", "clip_eps"):  # the checked scalars of a valid config are finite and positive
        v = getattr(cfg, name_, 1.0)
        assert v > 0 and math.isfinite(v), (name_, v)


@settings(max_examples=150, **SETTINGS)
@given(data=st.data())
def test_pipeline_sections_build_or_raise_config_error(data):
    from rlhf.commands.pipeline import SECTION, PipelineConfig

    sections = sorted(set(SECTION.values()))
    mapping = {}
    for sec in data.draw(st.lists(st.sampled_from(sections + ["run_ppo", "run_dpo", "nope"]), max_size=3)):
        if sec.startswith("run_") or sec == "nope":
            mapping[sec] = data.draw(values)
            continue
        cls = type(getattr(PipelineConfig(), sec))
        names = [f.name for f in dataclasses.fields(cls)]
        mapping[sec] = data.draw(st.one_of(values, st.dictionaries(st.sampled_from(names + ["typo"]), values,
                                                                   max_size=3)))
    try:
        cfg = build_config(PipelineConfig, mapping)
    except Exception as e:  # noqa: BLE001
        assert isinstance(e, ConfigError), f"{type(e).__name__}: {e} for {mapping}"
        assert "\n" not in str(e)
        return
    assert isinstance(cfg, PipelineConfig)


@settings(max_examples=200, **SETTINGS)
@given(raw=st.one_of(st.text(max_size=60), st.binary(max_size=40),
                     st.lists(st.tuples(st.sampled_from(["lr", "batch_size", "sft", "  - x", "seed", ":"]),
                                        st.sampled_from([": 1", ": [", ": {a: 1}", ":", " 1", ": 'x", ": 1e-3", "\t"])),
                              max_size=4).map(lambda kv: "\n".join(k + v for k, v in kv))))
def test_yaml_text_loads_a_mapping_or_a_user_error(raw):
    d = _scratch_dir()
    p = d / "c.yaml"
    p.write_bytes(raw if isinstance(raw, bytes) else raw.encode("utf-8", "surrogatepass"))
    try:
        data = load_yaml(p)
    except Exception as e:  # noqa: BLE001
        _one_line(e)
        return
    assert isinstance(data, dict)


@settings(max_examples=200, **SETTINGS)
@given(data=st.data(), name=st.sampled_from(["sft", "dpo", "ppo", "control", "pipeline"]))
def test_command_lines_resolve_or_raise_user_error(data, name):
    spec = COMMANDS[name]
    cls = _import(spec.config)
    parser = build_parser(name, spec, cls)
    flags = [s for a in parser._actions for s in a.option_strings if s.startswith("--") and "." not in s[2:3]]
    flags = [f for f in flags if f not in ("--help", "--config", "--debug")] + ["--lrr", "--dpo.bta"]
    argv: list[str] = []
    for flag in data.draw(st.lists(st.sampled_from(flags), max_size=4)):
        argv.append(flag)
        if data.draw(st.booleans()) or flag not in ("--resume", "--overwrite"):
            argv.append(data.draw(st.one_of(st.text(max_size=6).filter(lambda s: not s.startswith("-")),
                                            st.sampled_from(["1", "0", "-1", "-3e-4", "1e9", "true", "null", "a,b"]))))
    try:
        ns, unknown = parser.parse_known_args(argv)
        if unknown:
            raise UserError(f"unknown option '{unknown[0]}'")
        cfg = resolve_config(cls, ns.config, ns)
    except Exception as e:  # noqa: BLE001
        _one_line(e, printed=True)
        return
    assert isinstance(cfg, cls)
    assert isinstance(ns, argparse.Namespace)
