# The README's commands. Each target creates .venv when it is missing.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
CONFIG  ?= deploy/configs/cartpole.toml
ARGS    ?=

CLUSTER_STAMP := $(VENV)/.installed-cluster
# `make train` installs only what the default job needs (no test extras).
TRAIN_STAMP := $(VENV)/.installed-train

.PHONY: setup train test bench clean cluster-setup local-cluster

# One install recipe: the venv, pip, torch first and pinned (the CPU build
# that installs from local disk), then qfleet with the extra $(1) (none: the base).
define venv_install
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet torch==2.13.0
	$(BIN)/pip install --quiet -e '.$(if $(1),[$(1)])'
	touch $@
endef

$(TRAIN_STAMP): pyproject.toml
	$(call venv_install,)

$(STAMP): pyproject.toml
	$(call venv_install,test)

setup: $(STAMP)

# qfleet[cluster] (ray[default]: `ray job submit`, the dashboard), for deploy/local-cluster.sh.
$(CLUSTER_STAMP): pyproject.toml
	$(call venv_install,cluster)

cluster-setup: $(CLUSTER_STAMP)

# A head and two worker nodes on this machine, the default job submitted to them (ARGS: qfleet train's).
local-cluster:
	bash deploy/local-cluster.sh $(ARGS)

train: $(TRAIN_STAMP)
	$(BIN)/qfleet train $(CONFIG) $(ARGS)
	@echo "qfleet is in $(BIN)/: 'source $(BIN)/activate' puts it on your PATH for the README's qfleet commands"

# The habits first: ruff's lint and format, the import rules of pyproject.toml's
# [tool.importlinter] (seconds); then the type check ([tool.mypy]) and the unit
# tests side by side (a cold mypy is about a minute of one core: beside them it
# costs less than after them; either failing fails the target); then the
# integration tests.
test: $(STAMP)
	$(BIN)/ruff check --quiet .
	$(BIN)/ruff format --check --quiet .
	$(BIN)/lint-imports --no-cache
	$(BIN)/mypy & types=$$!; \
	$(BIN)/python -m pytest -q -n 2 tests/unit; unit=$$?; \
	wait $$types && test $$unit = 0
	$(BIN)/python -m pytest -q --durations=15 tests/integration

bench: $(STAMP)
	$(BIN)/pip install --quiet -e '.[test,bench]'
	$(BIN)/python tests/bench/run_all.py $(ARGS)

clean:
	rm -rf $(VENV) runs .pytest_cache .hypothesis
