# The two commands the README documents: `make demo` and `make test`.
# Both create the virtual environment themselves and are idempotent.
PYTHON ?= python3
VENV ?= .venv
# The one place that says where torch comes from. On the project's machines
# `torch==2.13.0` resolves to the CPU wheel on local disk; it must be installed before
# the other dependencies or pip pulls a multi-GB CUDA build. With a GPU, override:
#   make test TORCH_SPEC="torch --index-url https://download.pytorch.org/whl/cu128"
TORCH_SPEC ?= torch==2.13.0
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
export HF_HUB_OFFLINE ?= 1
export HF_DATASETS_OFFLINE ?= 1
export TOKENIZERS_PARALLELISM ?= false

.PHONY: install test demo bench clean

$(STAMP): pyproject.toml Makefile
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q $(TORCH_SPEC)
	$(BIN)/python -m pip install -q -e ".[dev,bench]"
	touch $(STAMP)

install: $(STAMP)

# One pytest worker per core (pytest-xdist): the suite is CPU-bound and its tests are independent.
test: install
	$(BIN)/python -m pytest -q -n auto

# Threads: every core by default (set_threads). Measured on an idle 2-core AMD EPYC without AVX-512 (fp32 matmul
# peak 67 GFLOP/s, 2026-12-22), one checkout: pipeline 5:09 with 1 thread, 4:04 with 2 (base 127 -> 115 s, sft
# 48 -> 35, reward 39 -> 26, ppo 50 -> 33); a fresh clone with 2: 4:36. On the earlier AMX machine 1 thread was
# as fast; on a machine shared with other jobs, `make demo RLHF_THREADS=1` keeps intra-op threads from spinning
# against each other.
demo: install
	$(BIN)/rlhf pipeline --config configs/sentiment/pipeline.yaml --output_dir runs/demo --resume

clean:
	rm -rf $(VENV) runs
