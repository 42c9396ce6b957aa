"""The bad-input catalogue: every user mistake is ONE line ``error: ...`` on stderr, exit code 2, no traceback
(unless ``--debug``), and nothing already written is damaged.

Each case runs the CLI in-process (``cli.main.main(argv)``) on the tiny worlds of ``conftest.py``. The cases:
config file missing / YAML syntax error (with its line) / unknown key or flag (with the closest valid one) /
wrong type / out-of-range values; model path missing / hub id with the hub offline (fast); tokenizer without
EOS (and without pad: one is added); data set missing / empty / malformed JSON line (file and line) / missing,
empty or wrongly typed field / prompt longer than the maximum length / chosen equal to rejected; unknown
environment id / unsupported action space; disk full while saving the config, a checkpoint, the final model,
a control checkpoint or a metrics row.
"""

from __future__ import annotations

import errno
import hashlib
import json
import shutil
import time
from pathlib import Path

import pytest

import tests.rl_core.control.envs  # noqa: F401  (registers RlhfTest/MultiDiscrete-v0)
from cli.main import main
from rl_core.infra.config import UserError
from tests.reliability import harness
from tests.reliability.conftest import assert_same_run, compare_runs, write_jsonl


def one_line_error(code: int, capsys, *needles: str) -> str:
    """Assert exit code 2 and exactly one ``error:`` line, the last on stderr, with no traceback; return it."""
    err = capsys.readouterr().err
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert code == 2, err[-3000:]
    assert "Traceback" not in err, err[-3000:]
    errors = [ln for ln in lines if ln.startswith("error: ")]
    assert len(errors) == 1 and lines[-1] == errors[0], lines[-5:]
    for n in needles:
        assert n in errors[0], (n, errors[0])
    return errors[0]


def snapshot(root: Path) -> dict[str, str]:
    """sha256 of every file under ``root`` (relative path -> digest)."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture
def sft_argv(stage_argv):
    return list(stage_argv["sft"])


def _with(argv: list[str], flag: str, value: str) -> list[str]:
    """``argv`` with ``flag``'s value replaced."""
    i = argv.index(flag)
    return [*argv[:i + 1], value, *argv[i + 2:]]


# ----------------------------------------------------------------------------- config
def test_missing_config_file(tmp_path, capsys):
    one_line_error(main(["sft", "--config", str(tmp_path / "nope.yaml")]), capsys, "config file not found",
                   "nope.yaml")


def test_yaml_syntax_error_names_its_line(tmp_path, capsys):
    cfg = tmp_path / "bad.yaml"
    cfg.write_text("lr: 0.001\nbatch_size: 4\nmax_steps: [1, 2\nseed: 0\n")
    one_line_error(main(["sft", "--config", str(cfg)]), capsys, "YAML syntax error in", "bad.yaml line 4")


@pytest.mark.parametrize("text, needle", [
    ("batch_sise: 4\n", "unknown key 'batch_sise'; did you mean 'batch_size'?"),
    ("sft:\n  lr: 0.1\n", "unknown key 'sft'"),
])
def test_unknown_key_names_the_closest(tmp_path, capsys, text, needle):
    cfg = tmp_path / "c.yaml"
    cfg.write_text(text)
    one_line_error(main(["sft", "--config", str(cfg), "--output_dir", str(tmp_path / "o")]), capsys, needle)


def test_unknown_flag_names_the_closest(tmp_path, capsys):
    one_line_error(main(["dpo", "--bta", "0.1", "--output_dir", str(tmp_path / "o")]), capsys,
                   "unknown option '--bta'", "did you mean '--beta'")


@pytest.mark.parametrize("where, argv_extra, text, needle", [
    ("yaml", [], "batch_size: four\n", "batch_size: expected int, got 'four'"),
    ("yaml", [], "lr: [0.1]\n", "lr: expected float"),
    ("yaml", [], "tensorboard: maybe\n", "tensorboard: expected true or false"),
    ("flag", ["--max_steps", "many"], "", "--max_steps: expected int, got 'many'"),
    ("flag", ["--precision", "fp8"], "", "precision: expected one of fp32|bf16, got 'fp8'"),
])
def test_wrong_type(tmp_path, capsys, where, argv_extra, text, needle):
    argv = ["sft", "--output_dir", str(tmp_path / "o"), *argv_extra]
    if text:
        (tmp_path / "c.yaml").write_text(text)
        argv += ["--config", str(tmp_path / "c.yaml")]
    one_line_error(main(argv), capsys, needle)


@pytest.mark.parametrize("argv, needle", [
    (["sft", "--lr", "-1"], "lr must be > 0, got -1.0"),
    (["sft", "--lr", "1e39"], "lr must be a finite number"),
    (["sft", "--batch_size", "0"], "batch_size must be > 0, got 0"),
    (["dpo", "--beta", "0"], "beta must be > 0"),
    (["dpo", "--beta", "-0.1"], "beta must be > 0"),
    (["ppo", "--clip_eps", "0"], "clip_eps must be > 0"),
    (["ppo", "--clip_eps", "-0.2"], "clip_eps must be > 0"),
    (["ppo", "--batch_size", "0"], "batch_size must be > 0"),
    (["reward", "--lr", "0"], "lr must be > 0"),
    (["control", "--clip_eps", "0"], "clip_eps must be > 0"),
    (["control", "--lr", "-3e-4"], "lr must be > 0"),
    (["control", "--num_envs", "0"], "num_envs must be > 0"),
    (["control", "--gamma", "1.5"], "gamma must be in [0.0, 1.0]"),
    (["pipeline", "--dpo.beta", "0"], "dpo.beta must be > 0"),
    # the generic checks of every numeric field: finite floats, ints within int64, seeds numpy can take
    (["dpo", "--beta", "inf"], "beta must be finite, got inf"),
    (["sft", "--lr", "nan"], "lr must be a number, got nan"),
    (["ppo", "--kl_coef", "nan"], "kl_coef must be a number, got nan"),
    (["control", "--gamma", "nan"], "gamma must be a number, got nan"),
    (["sft", "--max_steps", "1e30"], "max_steps must fit a 64-bit integer"),
    (["sft", "--seed", "99999999999"], "seed must be in [0, 4294967295], got 99999999999"),
    (["control", "--seed", "-1"], "seed must be in [0, 4294967295], got -1"),
    (["pipeline", "--sft.seed", "4294967296"], "sft.seed must be in [0, 4294967295]"),
])
def test_out_of_range_values(tmp_path, capsys, argv, needle):
    one_line_error(main([*argv, "--output_dir", str(tmp_path / "o")]), capsys, needle)
    assert not (tmp_path / "o").exists()  # refused before anything was written


# ----------------------------------------------------------------------------- models and tokenizers
def test_model_path_that_does_not_exist(sft_argv, tmp_path, capsys):
    argv = _with(sft_argv, "--model", str(tmp_path / "no" / "model"))
    one_line_error(main([*argv, "--output_dir", str(tmp_path / "o")]), capsys, "no such directory")


def test_hub_id_with_no_network_fails_fast(sft_argv, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    t0 = time.perf_counter()
    code = main([*_with(sft_argv, "--model", "some-org/some-model-that-is-not-cached"),
                 "--output_dir", str(tmp_path / "o")])
    assert time.perf_counter() - t0 < 30  # no network hang (the whole tiny run is in that budget)
    one_line_error(code, capsys, "some-org/some-model-that-is-not-cached", "HF_HUB_OFFLINE=1")


def test_hub_id_without_offline_mode_and_no_network_fails_fast(sft_argv, tmp_path, capsys, monkeypatch):
    """HF_HUB_OFFLINE unset on a machine without network: a short probe of the hub, not the client's retries."""
    import huggingface_hub.constants

    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", False)
    t0 = time.perf_counter()
    code = main([*_with(sft_argv, "--model", "some-org/some-model-that-is-not-cached"),
                 "--output_dir", str(tmp_path / "o")])
    assert time.perf_counter() - t0 < 30
    one_line_error(code, capsys, "some-org/some-model-that-is-not-cached", "could not provide it")


def _edit_tokenizer(model_dir: Path, dst: Path, drop: str) -> Path:
    """A copy of a model directory whose tokenizer has no ``drop`` token (``eos_token`` or ``pad_token``)."""
    shutil.copytree(model_dir, dst)
    for name in ("tokenizer_config.json", "special_tokens_map.json"):
        p = dst / name
        if p.exists():
            data = json.loads(p.read_text())
            data.pop(drop, None)
            p.write_text(json.dumps(data))
    for name in ("config.json", "generation_config.json"):
        p = dst / name
        data = json.loads(p.read_text())
        data.pop(drop.replace("_token", "_token_id"), None)
        p.write_text(json.dumps(data))
    return dst


def test_tokenizer_without_eos(sft_argv, tiny_model_dir, tmp_path, capsys):
    model = _edit_tokenizer(tiny_model_dir, tmp_path / "no_eos", "eos_token")
    argv = _with(sft_argv, "--model", str(model))
    one_line_error(main([*argv, "--output_dir", str(tmp_path / "o")]), capsys, "tokenizer has no EOS token")


def test_tokenizer_without_pad_gets_a_distinct_one(sft_argv, tiny_model_dir, tmp_path):
    """Not an error: a pad token distinct from EOS is added (and the embeddings resized), as DESIGN.md says."""
    from rlhf.models import load_tokenizer

    model = _edit_tokenizer(tiny_model_dir, tmp_path / "no_pad", "pad_token")
    tok = load_tokenizer(str(model))
    assert tok.pad_token_id is not None and tok.pad_token_id != tok.eos_token_id
    argv = _with(_with(sft_argv, "--model", str(model)), "--max_steps", "2")
    assert main([*argv, "--output_dir", str(tmp_path / "o")]) == 0


# ----------------------------------------------------------------------------- data
def _data_case(tmp_path: Path, name: str, content) -> Path:
    p = tmp_path / name
    if isinstance(content, bytes):
        p.write_bytes(content)
    elif isinstance(content, str):
        p.write_text(content)
    else:
        write_jsonl(p, content)
    return p


GOOD = {"prompt": "the movie was", "completion": "great ."}
DATA_CASES = {
    "missing file": (None, "no such data file"),
    "empty file": ("", "no rows (empty)"),
    "blank lines only": ("\n\n  \n", "no rows (empty)"),
    "malformed JSON line": ('{"prompt": "a", "completion": "b"}\n{"prompt": "a", "completion"\n',
                            "line 2: malformed JSON"),
    "not an object": ('["prompt", "completion"]\n', "line 1: expected a JSON object, got list"),
    "only malformed lines": ('{"prompt": \n', "line 1: malformed JSON"),
    "missing field": ([GOOD, {"prompt": "the plot"}], "line 2: field 'completion' is missing"),
    "empty field": ([GOOD, GOOD, {"prompt": "the plot", "completion": "   "}], "line 3: field 'completion' is empty"),
    "null field": ([{"prompt": None, "completion": "b"}], "line 1: field 'prompt' is missing (null)"),
    "wrong field type": ([{"prompt": 3, "completion": "b"}], "line 1: field 'prompt' must be a string"),
    "unknown format": ([{"question": "a", "answer": "b"}], "line 1: cannot tell the data format"),
    "not UTF-8": (b'{"prompt": "\xff\xfe", "completion": "b"}\n', "not UTF-8 text"),
    "unsupported file type": ("prompt,completion\n", "unsupported data file type '.txt'"),
}


@pytest.mark.parametrize("case", list(DATA_CASES))
def test_bad_sft_data_names_file_line_and_field(case, sft_argv, tmp_path, capsys):
    content, needle = DATA_CASES[case]
    name = "data.txt" if case == "unsupported file type" else "data.jsonl"
    path = tmp_path / name if content is None else _data_case(tmp_path, name, content)
    argv = _with(sft_argv, "--train_data", str(path))
    line = one_line_error(main([*argv, "--output_dir", str(tmp_path / "o")]), capsys, needle)
    assert str(path) in line


def test_prompt_longer_than_max_length(sft_argv, tmp_path, capsys):
    long_prompt = " ".join(["the movie was great"] * 20)
    path = write_jsonl(tmp_path / "long.jsonl", [GOOD, {"prompt": long_prompt, "completion": "great ."}])
    argv = _with(_with(sft_argv, "--train_data", str(path)), "--max_length", "16")
    one_line_error(main([*argv, "--truncation", "error", "--output_dir", str(tmp_path / "a")]), capsys,
                   f"{path} line 2:", "is longer than max_length 16")
    # with the default truncation a prompt that leaves no room is dropped: every example dropped is an error
    only_long = write_jsonl(tmp_path / "only_long.jsonl", [{"prompt": long_prompt, "completion": "great ."}])
    argv = _with(_with(sft_argv, "--train_data", str(only_long)), "--max_length", "16")
    one_line_error(main([*argv, "--output_dir", str(tmp_path / "b")]), capsys, "no examples left after truncation")


@pytest.mark.parametrize("stage", ["dpo", "reward"])
def test_preference_pair_errors(stage, stage_argv, tmp_path, capsys):
    argv = list(stage_argv[stage])
    same = write_jsonl(tmp_path / "same.jsonl", [{"prompt": "a", "chosen": " great .", "rejected": " great ."}])
    one_line_error(main([*_with(argv, "--train_data", str(same)), "--output_dir", str(tmp_path / "a")]), capsys,
                   f"{same} line 1: field 'rejected' is identical to 'chosen'")
    missing = write_jsonl(tmp_path / "missing.jsonl", [{"prompt": "a", "chosen": " great ."}])
    one_line_error(main([*_with(argv, "--train_data", str(missing)), "--output_dir", str(tmp_path / "b")]), capsys,
                   f"{missing} line 1: field 'rejected' is missing")
    long = write_jsonl(tmp_path / "long.jsonl", [{"prompt": " ".join(["the movie was"] * 30), "chosen": " great .",
                                                  "rejected": " bad ."}])
    one_line_error(main([*_with(_with(argv, "--train_data", str(long)), "--max_length", "16"), "--truncation",
                         "error", "--output_dir", str(tmp_path / "c")]), capsys, f"{long} line 1:", "max_length 16")


def test_ppo_prompt_errors(stage_argv, tmp_path, capsys):
    argv = list(stage_argv["ppo"])
    bad = write_jsonl(tmp_path / "prompts.jsonl", [{"prompt": "the movie was"}, {"text": "no prompt here"}])
    one_line_error(main([*_with(argv, "--train_prompts", str(bad)), "--output_dir", str(tmp_path / "a")]), capsys,
                   f"{bad} line 2: field 'prompt' is missing")
    empty = _data_case(tmp_path, "empty.jsonl", "")
    one_line_error(main([*_with(argv, "--test_prompts", str(empty)), "--output_dir", str(tmp_path / "b")]), capsys,
                   "no valid rows")


# ----------------------------------------------------------------------------- environments
@pytest.mark.parametrize("env_id, needle", [
    ("NoSuchEnv-v0", "cannot make environment 'NoSuchEnv-v0'"),
    ("RlhfTest/MultiDiscrete-v0", "unsupported action space"),
])
def test_control_environment_errors(env_id, needle, stage_argv, tmp_path, capsys):
    argv = [*stage_argv["control"], "--env_id", env_id, "--output_dir", str(tmp_path / "o")]
    one_line_error(main(argv), capsys, needle)


# ----------------------------------------------------------------------------- nothing already written is damaged
@pytest.fixture
def finished_sft(sft_argv, sft_files, tmp_path):
    """A finished sft run on its own copy of the training data: (argv, run dir, data file)."""
    data = tmp_path / "train.jsonl"
    shutil.copyfile(sft_files["train"], data)
    run = tmp_path / "run"
    argv = [*_with(_with(sft_argv, "--train_data", str(data)), "--max_steps", "3"), "--output_dir", str(run)]
    assert main(argv) == 0
    return argv, run, data


def test_existing_run_is_untouched_by_bad_input(finished_sft, tmp_path, capsys):
    argv, run, data = finished_sft
    before = snapshot(run)
    capsys.readouterr()
    # a bad value, a bad key, a refused second run, and --resume over data that has since gone bad
    one_line_error(main([*argv, "--lr", "-1"]), capsys, "lr must be > 0")
    (tmp_path / "bad.yaml").write_text("bach_size: 4\n")
    one_line_error(main([*argv, "--config", str(tmp_path / "bad.yaml")]), capsys, "did you mean 'batch_size'")
    one_line_error(main(argv), capsys, "already holds a run")
    data.write_text(data.read_text() + '{"prompt": "oops"\n')
    one_line_error(main([*argv, "--resume"]), capsys, f"train_data: {data} changed")  # refused: the data changed
    one_line_error(main([*argv, "--resume", "--resume_changed_inputs"]), capsys, f"{data} line 65: malformed JSON")
    assert snapshot(run) == before


def test_debug_shows_the_traceback(tmp_path):
    with pytest.raises(UserError, match="config file not found"):
        main(["sft", "--config", str(tmp_path / "nope.yaml"), "--debug"])


# ----------------------------------------------------------------------------- disk full
def _enospc(*args, **kwargs):
    raise OSError(errno.ENOSPC, "No space left on device")


def test_disk_full_writing_the_config_leaves_the_run_untouched(finished_sft, monkeypatch, capsys):
    import rl_core.infra.runs

    argv, run, _ = finished_sft
    before = snapshot(run)
    capsys.readouterr()
    monkeypatch.setattr(rl_core.infra.runs.os, "fsync", _enospc)  # the temporary file's flush fails
    one_line_error(main([*argv, "--resume"]), capsys, "could not write", "config.yaml", "No space left on device")
    monkeypatch.undo()
    assert snapshot(run) == before
    assert not [p for p in run.iterdir() if p.name.endswith(".tmp")]


def test_disk_full_during_a_checkpoint_keeps_the_last_one_and_resumes(sft_argv, references, tmp_path, monkeypatch,
                                                                     capsys):
    from accelerate import Accelerator

    run = tmp_path / "run"
    argv = [*sft_argv, "--output_dir", str(run)]
    real_save_state, seen = Accelerator.save_state, {}

    def full_disk_at_step_4(self, output_dir=None, **kw):
        if Path(output_dir).name.endswith("step-0000004"):
            (Path(output_dir) / "model.safetensors").write_bytes(b"\0" * 100)  # part of a file, then no space
            seen["before"] = snapshot(run / "checkpoints" / "step-0000003")
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_save_state(self, output_dir, **kw)

    monkeypatch.setattr(Accelerator, "save_state", full_disk_at_step_4)
    one_line_error(main(argv), capsys, "could not write checkpoint", "step-0000004", "No space left on device",
                   "step-0000003 is intact")
    monkeypatch.undo()
    assert harness.checkpoint_steps(run / "checkpoints") == [2, 3]
    assert not list((run / "checkpoints").glob(".tmp-*"))
    assert snapshot(run / "checkpoints" / "step-0000003") == seen["before"]
    # space freed: --resume continues from step 3 and ends where an uninterrupted run ends
    assert main([*argv, "--resume"]) == 0
    assert_same_run(compare_runs(references("sft").run, run, ["."], ["."]))


def test_disk_full_saving_the_final_model_says_how_to_resume(sft_argv, references, tmp_path, monkeypatch, capsys):
    import rlhf.models

    run = tmp_path / "run"
    argv = [*sft_argv, "--output_dir", str(run)]
    real = rlhf.models.save_model

    def full(model, tokenizer, out, *args, **kwargs):
        if Path(out) == run:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(model, tokenizer, out, *args, **kwargs)

    monkeypatch.setattr(rlhf.models, "save_model", full)
    one_line_error(main(argv), capsys, "could not save the final model", "No space left on device",
                   "step-0000006", "--resume")
    monkeypatch.undo()
    assert main([*argv, "--resume"]) == 0
    assert_same_run(compare_runs(references("sft").run, run, ["."], ["."]))


def test_disk_full_during_a_control_checkpoint(stage_argv, references, tmp_path, monkeypatch, capsys):
    import torch

    import rl_core.control.train as train

    run = tmp_path / "run"
    argv = [*stage_argv["control"], "--output_dir", str(run)]
    real_save, calls = torch.save, {"n": 0}

    def full_on_second(obj, f, *a, **k):
        if str(f).endswith("state.pt") and ".tmp-" in str(f):  # a control checkpoint being written
            calls["n"] += 1
            if calls["n"] == 2:
                Path(f).write_bytes(b"\0" * 100)
                raise OSError(errno.ENOSPC, "No space left on device")
        return real_save(obj, f, *a, **k)

    monkeypatch.setattr(train.torch, "save", full_on_second)
    one_line_error(main(argv), capsys, "control: could not write checkpoint", "No space left on device",
                   "is intact")
    monkeypatch.undo()
    assert len(list((run / "checkpoints").glob("step-*"))) == 1 and not list(run.rglob(".tmp-*"))
    assert main([*argv, "--resume"]) == 0
    assert_same_run(compare_runs(references("control").run, run, ["checkpoint.pt"], ["."]))


def test_disk_full_appending_a_metrics_row(sft_argv, tmp_path, monkeypatch, capsys):
    import rl_core.infra.runs

    real_log = rl_core.infra.runs.MetricsLogger.log

    def full(self, metrics, step):
        if step == 2:
            raise OSError(errno.ENOSPC, "No space left on device", str(self.path))
        return real_log(self, metrics, step)

    monkeypatch.setattr(rl_core.infra.runs.MetricsLogger, "log", full)
    one_line_error(main([*sft_argv, "--output_dir", str(tmp_path / "run")]), capsys, "could not write",
                   "metrics.jsonl", "No space left on device")


@pytest.mark.parametrize("error", [
    RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 576 vs 534"),  # what a full disk gives
    RuntimeError("basic_ios::clear: iostream error"),
])
def test_disk_full_while_optimizer_bin_is_written(error, sft_argv, references, tmp_path, monkeypatch, capsys):
    """torch.save reports a full disk as a RuntimeError, not an OSError: still one line, the temporary
    checkpoint removed, and --resume ends where an uninterrupted run ends."""
    import torch

    run = tmp_path / "run"
    argv = [*sft_argv, "--output_dir", str(run)]
    real_save = torch.save

    def full_at_step_4(obj, f, *a, **k):
        if ".tmp-step-0000004" in str(f) and str(f).endswith("optimizer.bin"):
            Path(f).write_bytes(b"PK\0\0")  # part of the zip, then the disk is full
            raise error
        return real_save(obj, f, *a, **k)

    monkeypatch.setattr(torch, "save", full_at_step_4)
    one_line_error(main(argv), capsys, "could not write checkpoint", "step-0000004",
                   "torch could not write a file (is the disk full?)", "free there", "step-0000003 is intact")
    monkeypatch.undo()
    assert not list((run / "checkpoints").glob(".tmp-*"))
    assert main([*argv, "--resume"]) == 0
    assert_same_run(compare_runs(references("sft").run, run, ["."], ["."]))


# ----------------------------------------------------------------------------- damaged models
def _damaged_copy(model_dir: Path, dst: Path, how: str) -> Path:
    shutil.copytree(model_dir, dst, ignore=shutil.ignore_patterns("checkpoints", "tensorboard"))
    weights = dst / "model.safetensors"
    data = bytearray(weights.read_bytes())
    if how == "truncated":
        weights.write_bytes(bytes(data[: len(data) // 2]))
    elif how == "corrupted header":
        data[20] ^= 0xFF
        weights.write_bytes(bytes(data))
    return dst


@pytest.mark.parametrize("how", ["truncated", "corrupted header"])
def test_damaged_model_weights(how, sft_argv, tiny_model_dir, tmp_path, capsys):
    model = _damaged_copy(tiny_model_dir, tmp_path / "model", how)
    argv = [*_with(sft_argv, "--model", str(model)), "--output_dir", str(tmp_path / "o")]
    one_line_error(main(argv), capsys, f"model {model}: model.safetensors is damaged")


def test_weights_that_do_not_match_config_json(sft_argv, tiny_model_dir, tmp_path, capsys):
    model = _damaged_copy(tiny_model_dir, tmp_path / "model", "none")
    config = json.loads((model / "config.json").read_text())
    config["intermediate_size"] *= 2
    (model / "config.json").write_text(json.dumps(config))
    argv = [*_with(sft_argv, "--model", str(model)), "--output_dir", str(tmp_path / "o")]
    one_line_error(main(argv), capsys, f"model {model}: the weights do not match its config.json")


@pytest.mark.parametrize("how", ["truncated", "corrupted header"])
def test_damaged_reward_model(how, stage_argv, ppo_world, tmp_path, capsys):
    rm = _damaged_copy(ppo_world["rm"], tmp_path / "rm", how)
    from rlhf.reward_model import RewardModel

    argv = [*_with(stage_argv["ppo"], "--reward_model", str(rm)), "--output_dir", str(tmp_path / "o")]
    one_line_error(main(argv), capsys, f"model {rm}: model.safetensors is damaged")
    with pytest.raises(UserError, match="model.safetensors is damaged"):
        RewardModel.from_pretrained(str(rm))


def test_disk_full_saving_an_intermediate_model_removes_its_temporary_dir(tmp_path, monkeypatch):
    """PPO's and DPO's models/step-N (save_model_atomic): the soak found the half-written .tmp-step-N left."""
    import rlhf.models

    def full(model, tokenizer, out, state_dict=None):
        Path(out).mkdir(parents=True)
        (Path(out) / "model.safetensors").write_bytes(b"\0" * 10)
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(rlhf.models, "save_model", full)
    with pytest.raises(UserError, match=r"could not save the model .*step-0000003 \(No space left on device; .* free"):
        rlhf.models.save_model_atomic(None, None, tmp_path / "models" / "step-0000003")
    assert not list((tmp_path / "models").iterdir())


@pytest.mark.parametrize("p, needle", [(1.5, "must be a probability in [0, 1], got 1.5"),
                                       (-0.2, "must be a probability in [0, 1], got -0.2")])
def test_pair_probabilities_outside_0_1(p, needle, stage_argv, pairs_files, tmp_path, capsys):
    rows = [json.loads(ln) for ln in pairs_files["test"].read_text().splitlines()]
    rows[1]["p_chosen"] = p
    bad = write_jsonl(tmp_path / "eval.jsonl", rows)
    argv = [*_with(stage_argv["reward"], "--eval_data", str(bad)), "--output_dir", str(tmp_path / "o")]
    one_line_error(main(argv), capsys, f"{bad} line 2: field 'p_chosen' {needle}")


# ----------------------------------------------------------------------------- chat rows, unknown tokens
def test_sft_file_mixing_text_and_chat_rows(sft_argv, tmp_path, capsys):
    chat = {"prompt": [{"role": "user", "content": "the movie was"}],
            "completion": [{"role": "assistant", "content": "great ."}]}
    mixed = write_jsonl(tmp_path / "mixed.jsonl", [GOOD, GOOD, chat])
    argv = [*_with(sft_argv, "--train_data", str(mixed)), "--output_dir", str(tmp_path / "o")]
    one_line_error(main(argv), capsys, f"{mixed} line 3: field 'prompt' is a message list but the first row's is "
                   "a string")


STRICT_TEMPLATE = ("{% for m in messages %}{% if (m['role'] == 'user') != (loop.index0 % 2 == 0) %}"
                   "{{ raise_exception('Conversation roles must alternate user/assistant/user/assistant/...') }}"
                   "{% endif %}{{ m['role'] }}: {{ m['content'] }}\n{% endfor %}"
                   "{% if add_generation_prompt %}assistant:{% endif %}")


def test_chat_rows_the_template_refuses_name_the_row(sft_argv, tiny_model_dir, tmp_path, capsys):
    model = tmp_path / "model"
    shutil.copytree(tiny_model_dir, model)
    cfg_path = model / "tokenizer_config.json"
    cfg = json.loads(cfg_path.read_text())
    cfg.pop("chat_template", None)
    cfg_path.write_text(json.dumps(cfg))
    (model / "chat_template.jinja").write_text(STRICT_TEMPLATE)
    ok = {"messages": [{"role": "user", "content": "the movie was"}, {"role": "assistant", "content": "great ."}]}
    bad = {"messages": [{"role": "user", "content": "the movie"}, {"role": "user", "content": "was"},
                        {"role": "assistant", "content": "great ."}]}
    data = write_jsonl(tmp_path / "chat.jsonl", [ok, ok, bad])
    argv = [*_with(_with(sft_argv, "--model", str(model)), "--train_data", str(data)),
            "--output_dir", str(tmp_path / "o")]
    one_line_error(main(argv), capsys, f"{data} line 3: the chat template refuses this conversation",
                   "roles must alternate")


def test_mostly_unknown_tokens_warn(tokenizer, capsys):
    from rlhf.data import warn_unknown_tokens

    if tokenizer.unk_token_id is None:
        pytest.skip("this tokenizer has no unknown token")
    ids = tokenizer("映画は素晴らしかった 映画はひどかった", add_special_tokens=False)["input_ids"]
    share = warn_unknown_tokens(tokenizer, [ids], "x.jsonl")
    assert share > 0.5
    err = capsys.readouterr().err
    assert "warning: x.jsonl:" in err and "of the tokens are unknown to the tokenizer" in err
    ok = tokenizer("the movie was great .", add_special_tokens=False)["input_ids"]
    assert warn_unknown_tokens(tokenizer, [ok], "y.jsonl") == 0.0 and "warning" not in capsys.readouterr().err


# ----------------------------------------------------------------------------- the model's positions
def test_prompt_plus_response_beyond_the_models_positions(tiny_model_dir, tmp_path, capsys):
    """The tiny model takes 128 positions: a longer prompt used to fail with an IndexError inside the model."""
    from transformers import AutoConfig

    limit = AutoConfig.from_pretrained(tiny_model_dir).max_position_embeddings
    prompts = write_jsonl(tmp_path / "p.jsonl", [{"prompt": " ".join(["the movie was great"] * limit)}])
    base = ["generate", "--model", str(tiny_model_dir), "--prompts_file", str(prompts), "--threads", "1"]
    assert main([*base, "--max_new_tokens", "4", "--output_file", str(tmp_path / "out.jsonl")]) == 0
    err = capsys.readouterr().err
    assert f"keep their last {limit - 4}: the model takes {limit} positions" in err, err[-2000:]
    one_line_error(main([*base, "--max_new_tokens", str(limit)]), capsys,
                   f"max_new_tokens {limit} leaves no room for a prompt: the model takes {limit} positions")
