# Two commands on a fresh machine: `make compare` and `make test`.
# Both build .venv on first use. torch is pinned first so that nothing pulls a CUDA build.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin

.PHONY: venv compare test bench clean

$(BIN)/.installed: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[dev,dask,bo,contrib,video]'
	touch $@

venv: $(BIN)/.installed

compare: venv
	$(BIN)/python -m experiments.compare $(ARGS)

test: venv
	$(BIN)/python -m pytest

bench: venv
	$(BIN)/python -m benchmarks.run_all

clean:
	rm -rf $(VENV) build *.egg-info
