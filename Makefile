# `make run` and `make test` each create .venv and install the project when it is missing or stale.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
PYTEST_ARGS ?= -m "not soak"

.PHONY: run test lint bench clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e ".[dev]"
	touch $(STAMP)

run: $(STAMP)
	$(BIN)/mintrl up --suite MT10 --method mint

test: $(STAMP)
	$(BIN)/ruff check shared services tests bench
	$(BIN)/python -m pytest $(PYTEST_ARGS)

lint: $(STAMP)
	$(BIN)/ruff check shared services tests bench

bench: $(STAMP)
	$(BIN)/mintrl bench learner --json

clean:
	rm -rf $(VENV) build *.egg-info
