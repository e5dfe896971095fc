# The two set-up commands of the README. Each creates .venv on first use, so on a fresh machine
#   make run    trains the default preset (built-in tiny model, two-digit addition, offline)
#   make test   runs the test suite, in two worker processes (pytest-xdist; each test file stays in one worker, so its
#               module fixtures are built once)
# TORCH picks the torch build: the default pin installs the CPU wheel kept on this project's
# machines in seconds; elsewhere `make TORCH=torch run` takes whatever build suits the machine.
PYTHON ?= python3
VENV ?= .venv
TORCH ?= torch==2.13.0
ARGS ?=
BIN := $(VENV)/bin

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q "$(TORCH)"
	$(BIN)/python -m pip install -q -e ".[dev]"
	touch $@

run: $(VENV)/.installed
	$(BIN)/grpo-lm train $(ARGS)

test: $(VENV)/.installed
	$(BIN)/python -m pytest -q -n 2 --dist loadfile --durations=15

slow-test: $(VENV)/.installed
	$(BIN)/python -m pytest -q -m slow

.PHONY: run test slow-test
