# The README's commands. Each target creates .venv when it is missing.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
CONFIG  ?= deploy/configs/cartpole.toml
ARGS    ?=

CLUSTER_STAMP := $(VENV)/.installed-cluster

.PHONY: setup train test bench clean cluster-setup local-cluster

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	# torch first and pinned: the CPU build that installs from local disk.
	$(BIN)/pip install --quiet torch==2.13.0
	$(BIN)/pip install --quiet -e '.[test]'
	touch $(STAMP)

setup: $(STAMP)

# qfleet[cluster] (ray[default]: `ray job submit`, the dashboard), for deploy/local-cluster.sh.
$(CLUSTER_STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet torch==2.13.0
	$(BIN)/pip install --quiet -e '.[cluster]'
	touch $(CLUSTER_STAMP)

cluster-setup: $(CLUSTER_STAMP)

# A head and two worker nodes on this machine, the default job submitted to them (ARGS: qfleet train's).
local-cluster:
	bash deploy/local-cluster.sh $(ARGS)

train: $(STAMP)
	$(BIN)/qfleet train $(CONFIG) $(ARGS)

test: $(STAMP)
	$(BIN)/python -m pytest -q

bench: $(STAMP)
	$(BIN)/pip install --quiet -e '.[test,bench]'
	$(BIN)/python tests/bench/run_all.py $(ARGS)

clean:
	rm -rf $(VENV) runs .pytest_cache .hypothesis
