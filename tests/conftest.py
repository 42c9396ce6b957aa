"""Shared test setup: offline hubs, one torch thread per test process, tiny local models and data.

Everything a test needs is built here from code (the task's tokenizer, a 2-layer Llama): no test touches
the network. The environment variables are set before any Hugging Face library is imported.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
os.environ.setdefault("TRANSFORMERS_NO_ADVISORY_WARNINGS", "1")
# datasets writes an Arrow cache for every file it loads: keep it out of the user's home.
os.environ.setdefault("HF_DATASETS_CACHE", str(Path(tempfile.gettempdir()) / f"rlhf-tests-{os.getuid()}" / "datasets"))

import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)  # tests run in parallel processes on 2 cores; tiny models gain nothing from threads


class _CurrentStderr:
    """Writes to whatever ``sys.stderr`` is now (a test's capsys stream, or the session's)."""

    def write(self, text: str) -> int:
        import sys

        return sys.stderr.write(text)

    def flush(self) -> None:
        import sys

        sys.stderr.flush()


# transformers' library logger binds its StreamHandler to the sys.stderr of the moment it is first configured:
# configured inside a test, it keeps that test's capsys stream, and once the stream is closed every later
# transformers warning in the process prints a "--- Logging error ---" traceback into another test's stderr
# (tests/reliability/test_bad_input.py failed that way when run on its own). Route it to the current stderr.
import logging as _logging  # noqa: E402

from transformers.utils import logging as _hf_logging  # noqa: E402

_hf_logging.get_logger("transformers")  # configures the library root logger and its default handler
for _handler in _logging.getLogger("transformers").handlers:
    if isinstance(_handler, _logging.StreamHandler):
        _handler.setStream(_CurrentStderr())

TINY_LM = dict(hidden_size=32, num_layers=2, num_heads=2, intermediate_size=64, max_position_embeddings=64)


@pytest.fixture(scope="session")
def tokenizer_dir(tmp_path_factory) -> Path:
    """The sentiment task's word-level tokenizer (pad 0 != eos 1, chat template), saved to a directory."""
    from rlhf.tasks.sentiment import build_tokenizer

    d = tmp_path_factory.mktemp("tokenizer")
    build_tokenizer(d)
    return d


@pytest.fixture(scope="session")
def tokenizer(tokenizer_dir):
    from rlhf.models import load_tokenizer

    return load_tokenizer(str(tokenizer_dir))


@pytest.fixture(scope="session")
def tiny_model_dir(tmp_path_factory, tokenizer) -> Path:
    """A saved 2-layer Llama (about 40k parameters) with the task tokenizer: a plain HF directory."""
    from rlhf.models import build_tiny_lm, save_model

    d = tmp_path_factory.mktemp("tiny_llama")
    model = build_tiny_lm(tokenizer, "llama", seed=0, **TINY_LM)
    save_model(model, tokenizer, d)
    return d


def write_jsonl(path: Path, rows: list[dict]) -> Path:
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return path


@pytest.fixture(scope="session")
def sft_files(tmp_path_factory) -> dict[str, Path]:
    """Small prompt/completion train/test files and a text corpus drawn from the task's grammar."""
    import random

    from rlhf.tasks.sentiment import sample_corpus, sample_review

    d = tmp_path_factory.mktemp("sft_data")
    rng = random.Random(0)
    pairs = [sample_review(rng) for _ in range(96)]
    return {
        "train": write_jsonl(d / "sft_train.jsonl", [{"prompt": p, "completion": c} for p, c in pairs[:64]]),
        "test": write_jsonl(d / "sft_test.jsonl", [{"prompt": p, "completion": c} for p, c in pairs[64:]]),
        "corpus": write_jsonl(d / "corpus.jsonl", [{"text": t} for t in sample_corpus(64, 0)]),
    }
