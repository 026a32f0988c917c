# Two commands on a fresh machine: `make demo` (install + the main job on the embedded default) and
# `make test` (install + lint + the whole test suite). torch is installed first from the local CPU wheel and
# pinned by constraints.txt so nothing can swap in a CUDA build.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.lyftprep-installed

.PHONY: install demo test lint bench study clean

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip -c constraints.txt
	$(BIN)/python -m pip install -q -c constraints.txt torch==2.13.0
	$(BIN)/python -m pip install -q -c constraints.txt -e ".[torch,test]"
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/lyftprep build

lint: $(STAMP)
	$(BIN)/ruff check --no-cache .
	$(BIN)/ruff format --check .

test: lint
	$(BIN)/python -m pytest -q

bench: $(STAMP)
	$(BIN)/python -m benchmarks.run

study: $(STAMP)
	$(BIN)/lyftprep train --study pipelines/study.yaml --small

clean:
	rm -rf $(VENV) .lyftprep
