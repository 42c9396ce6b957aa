"""List-valued flags take space-separated values, comma-separated ones, or a mix (`--models a b`)."""

from __future__ import annotations

import pytest

from cli.main import COMMANDS, _import, build_parser, main


def _resolve(argv: list[str]):
    from cli.config import resolve_config

    spec = COMMANDS["evaluate"]
    cls = _import(spec.config)
    ns, unknown = build_parser("evaluate", spec, cls).parse_known_args(argv)
    assert not unknown
    return resolve_config(cls, None, ns)


@pytest.mark.parametrize("argv, models", [
    (["--models", "a", "b"], ["a", "b"]),
    (["--models", "a,b"], ["a", "b"]),
    (["--models", "a,b", "c"], ["a", "b", "c"]),
    (["--models", "a"], ["a"]),
    (["--models", ""], []),
])
def test_list_flag_forms(argv, models):
    assert _resolve(argv).models == models


def test_space_separated_list_then_other_flags():
    cfg = _resolve(["--models", "runs/a", "runs/b", "--names", "A", "B", "--max_prompts", "3"])
    assert cfg.models == ["runs/a", "runs/b"] and cfg.names == ["A", "B"] and cfg.max_prompts == 3


def test_a_list_flag_is_no_longer_an_unknown_option(capsys):
    # `--models a b` used to fail with "unknown option 'b'"; now b is a model (that does not exist)
    assert main(["evaluate", "--models", "/nonexistent/a", "/nonexistent/b", "--prompts", "/nonexistent/p.jsonl",
                 "--output_dir", "/tmp/never-written"]) == 2
    assert "unknown option" not in capsys.readouterr().err
