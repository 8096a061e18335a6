# reach: one target per case study; every stage is a file target under artifacts/<case>/<profile>/.
PROFILE ?= cpu
DEVICE ?= cpu
PYTHON ?= python3
VENV := .venv
REACH := $(VENV)/bin/reach
STAMP := $(VENV)/.installed
FLAGS = --profile $(PROFILE) --device $(DEVICE)

.PHONY: install test lint drone2d quadrotor f1tenth pubsub clean-artifacts help

help:
	@echo "make install | test | drone2d | quadrotor | f1tenth | pubsub  (PROFILE=$(PROFILE) DEVICE=$(DEVICE))"

install: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(VENV)/bin/python || $(PYTHON) -m venv $(VENV)
	$(VENV)/bin/pip install --quiet torch==2.13.0
	$(VENV)/bin/pip install --quiet -e '.[dev]'
	touch $(STAMP)

lint: $(STAMP)
	$(VENV)/bin/ruff check .

test: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/pytest

# ---- drone2d -------------------------------------------------------------------------------
D2 := artifacts/drone2d/$(PROFILE)
D2CFG := pipelines/drone2d.yaml

drone2d: $(D2)/boot.h5 $(D2)/groundtruth.h5
	@$(REACH) info $(D2)/boot.h5
	@$(REACH) info $(D2)/groundtruth.h5

$(D2)/mpc.h5: $(D2CFG) $(STAMP)
	$(REACH) gen-mpc --config $(D2CFG) $(FLAGS) --out $@

$(D2)/boot.h5: $(D2)/mpc.h5
	$(REACH) bootstrap --config $(D2CFG) $(FLAGS) --input $< --out $@

$(D2)/groundtruth.h5: $(D2CFG) $(STAMP)
	$(REACH) ground-truth --config $(D2CFG) $(FLAGS) --out $@

# ---- case studies of later issues ----------------------------------------------------------
quadrotor f1tenth pubsub:
	@echo "make $@: this case study is not built yet (see the open issues)"; exit 2

clean-artifacts:
	rm -rf artifacts/*/$(PROFILE)
