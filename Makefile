# forcelang: `make repro` runs the pipeline, `make test` runs the tests. Both install into .venv first.
VENV   ?= .venv
PYTHON ?= python3
BIN    := $(CURDIR)/$(VENV)/bin
STAMP  := $(VENV)/.installed
PORT   ?= 5000
export PATH := $(BIN):$(PATH)

.PHONY: install test test-fast repro bench mlflow-ui clean

install: $(STAMP)

# torch==2.13.0 in the same pip call keeps pip on the CPU wheel (an unpinned torch pulls a CUDA build).
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet torch==2.13.0 -e '.[dev]'
	touch $(STAMP)

test: install
	$(BIN)/python -m pytest

test-fast: install
	$(BIN)/python -m pytest -m "not slow"

repro: install
	$(BIN)/dvc repro

bench: install
	$(BIN)/python bench/bench_train.py
	$(BIN)/python bench/bench_grid.py

mlflow-ui: install
	$(BIN)/python -m forcelang.tracking_ui --port $(PORT)

clean:
	rm -rf $(VENV) .pytest_cache
