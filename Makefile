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

# The demo's models are tiny and dispatch-bound: one torch thread per process is as fast
# on an idle machine and far faster on a shared one (intra-op threads spin against each
# other). Override with `make demo RLHF_THREADS=2`.
demo: install
	RLHF_THREADS=$${RLHF_THREADS:-1} $(BIN)/rlhf pipeline --config configs/sentiment/pipeline.yaml --output_dir runs/demo --resume

clean:
	rm -rf $(VENV) runs
