"""The config system: precedence, spellings, errors, help, output-dir protection."""

from __future__ import annotations

import dataclasses
from typing import Literal, Optional

import pytest
import yaml
from hypothesis import given, settings, strategies as st

from cli.config import build_config, coerce, load_yaml, resolve_config
from cli.main import Command, build_parser, main
from rl_core.infra.config import ConfigError, UserError, check, option
from rl_core.infra.runs import prepare_output_dir


@dataclasses.dataclass
class Sub:
    lr: float = option(1e-3, "section learning rate")
    steps: int = option(10, "section steps")


@dataclasses.dataclass
class Toy:
    output_dir: str = option("runs/toy", "where outputs go")
    lr: float = option(3e-4, "learning rate")
    batch_size: int = option(8, "batch size")
    algo: Literal["ppo", "a2c"] = option("ppo", "algorithm")
    flag: bool = option(False, "a flag")
    tags: list[str] = option([], "tags")
    maybe: Optional[int] = option(None, "optional int")
    sub: Sub = option(Sub(steps=5), "a nested section")

    def __post_init__(self) -> None:
        check(self.lr > 0, f"lr must be > 0, got {self.lr}")
        check(self.batch_size > 0, f"batch_size must be > 0, got {self.batch_size}")


SPEC = Command("x:y", "x:y", "toy command")


def resolve(argv: list[str]) -> Toy:
    parser = build_parser("toy", SPEC, Toy)
    ns, unknown = parser.parse_known_args(argv)
    assert not unknown
    return resolve_config(Toy, ns.config, ns)


def write(tmp_path, text: str) -> str:
    p = tmp_path / "c.yaml"
    p.write_text(text)
    return str(p)


def test_defaults_yaml_flags_precedence(tmp_path):
    assert resolve([]) == Toy()
    f = write(tmp_path, "lr: 1e-3\nbatch-size: 4\nalgo: a2c\nsub:\n  lr: 0.5\n")
    cfg = resolve(["--config", f])
    assert (cfg.lr, cfg.batch_size, cfg.algo, cfg.sub.lr, cfg.sub.steps) == (1e-3, 4, "a2c", 0.5, 5)
    cfg = resolve(["--config", f, "--batch_size", "16", "--output-dir", "o", "--flag", "--tags", "a,b",
                   "--sub.steps", "7", "--maybe", "3"])
    assert (cfg.batch_size, cfg.output_dir, cfg.flag, cfg.tags, cfg.sub.steps, cfg.maybe) == (16, "o", True, ["a", "b"], 7, 3)
    assert cfg.lr == 1e-3 and cfg.sub.lr == 0.5  # file values survive where no flag was given
    assert resolve(["--flag", "false"]).flag is False


@pytest.mark.parametrize("text, message", [
    ("lrr: 1\n", "unknown key 'lrr'; did you mean 'lr'?"),
    ("lr: abc\n", "lr: expected float, got 'abc'"),
    ("algo: ppp\n", "did you mean 'ppo'?"),
    ("lr: -1\n", "lr must be > 0"),
    ("batch_size: 0\n", "batch_size must be > 0"),
    ("batch_size: 1.5\n", "batch_size: expected int"),
    ("flag: 3\n", "flag: expected true or false"),
    ("sub: {stepz: 1}\n", "unknown key 'sub.stepz'; did you mean 'sub.steps'?"),
    ('"a\\nb": 1\n', "unknown key 'a\\nb'"),  # a key with a newline is shown escaped (found by hypothesis)
    ('sub: {"x\\ty": 1}\n', "unknown key 'sub.x\\ty'"),
    ("sub: 3\n", "expected a section"),
    ("- 1\n- 2\n", "must hold a mapping"),
])
def test_config_errors(tmp_path, text, message):
    with pytest.raises(UserError) as e:
        resolve(["--config", write(tmp_path, text)])
    assert message in str(e.value)
    assert "\n" not in str(e.value)


def test_yaml_syntax_error_names_line(tmp_path):
    with pytest.raises(UserError, match=r"YAML syntax error in .* line 2"):
        load_yaml(write(tmp_path, "lr: 1\nbad: x: y\n"))


def test_missing_config_file(tmp_path):
    with pytest.raises(UserError, match="config file not found"):
        load_yaml(tmp_path / "nope.yaml")


def test_flag_type_error():
    with pytest.raises(ConfigError, match="--batch_size: expected int"):
        resolve(["--batch_size", "many"])


def test_help_lists_every_field_with_default():
    text = build_parser("toy", SPEC, Toy).format_help()
    for f in ["--output_dir", "--output-dir", "--lr", "--batch_size", "--algo", "--sub.lr", "--sub.steps"]:
        assert f in text
    assert "default: 0.0003" in text and "default: 5" in text  # nested shows the parent's default


def test_cli_errors_are_one_line_exit_2(capsys):
    assert main(["nosuchcommand"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: unknown command") and err.count("\n") == 1
    assert main(["contrl"]) == 2
    assert "did you mean 'control'" in capsys.readouterr().err
    assert main([]) == 0 and "commands:" in capsys.readouterr().out


def test_output_dir_refused_unless_overwrite_or_resume(tmp_path):
    out = tmp_path / "run"
    cfg = Toy(output_dir=str(out))
    prepare_output_dir(out, cfg)
    assert (out / "config.yaml").is_file()
    assert yaml.safe_load((out / "config.yaml").read_text())["lr"] == cfg.lr
    prepare_output_dir(out, cfg)  # only a config: not a run yet
    (out / "metrics.jsonl").write_text("{}\n")
    with pytest.raises(UserError, match="already holds a run"):
        prepare_output_dir(out, cfg)
    assert (out / "metrics.jsonl").exists()  # nothing damaged
    prepare_output_dir(out, cfg, resume=True)
    assert (out / "metrics.jsonl").exists()
    with pytest.raises(UserError, match="config differs"):
        prepare_output_dir(out, Toy(output_dir=str(out), lr=1.0), resume=True)
    prepare_output_dir(out, cfg, overwrite=True)
    assert not (out / "metrics.jsonl").exists()


# Property-based: any YAML mapping gives either a valid config or a ConfigError, never a crash.
scalars = st.one_of(st.none(), st.booleans(), st.integers(-5, 5), st.floats(allow_nan=True), st.text(max_size=5))
values = st.one_of(scalars, st.lists(scalars, max_size=3), st.dictionaries(st.text(max_size=5), scalars, max_size=3))
keys = st.sampled_from(["lr", "batch_size", "algo", "flag", "tags", "maybe", "sub", "output_dir", "lrr", "x"])


@settings(max_examples=300, deadline=None)
@given(st.dictionaries(keys, values, max_size=5))
def test_build_config_never_crashes(data):
    try:
        cfg = build_config(Toy, data)
    except ConfigError as e:
        assert str(e) and "\n" not in str(e)
    else:
        assert isinstance(cfg, Toy)


@settings(max_examples=300, deadline=None)
@given(st.text(max_size=12), st.sampled_from([int, float, bool, str, Optional[int], list[int], Literal["a", "b"]]))
def test_coerce_cli_strings_never_crash(text, tp):
    try:
        coerce(text, tp, "key", from_cli=True)
    except ConfigError:
        pass
