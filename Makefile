# reach: one target per case study; every stage is a file target under artifacts/<case>/<profile>/.
PROFILE ?= cpu
DEVICE ?= cpu
SEED ?=
TEST_WORKERS ?= auto# pytest-xdist workers: one per core
PYTHON ?= python3
VENV := .venv
REACH := $(VENV)/bin/reach
STAMP := $(VENV)/.installed

.PHONY: install test test-fast lint clean-artifacts help

help:
	@echo "make install | test | test-fast | <case> | <case>-compare | <case>-ablation | artifacts/<case>/<folder>/<file>"
	@echo "     cases: $(CASES)"
	@echo "     (PROFILE=$(PROFILE) DEVICE=$(DEVICE) SEED=$(SEED))"

install: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(VENV)/bin/python || $(PYTHON) -m venv $(VENV)
	$(VENV)/bin/pip install --quiet torch==2.13.0
	$(VENV)/bin/pip install --quiet -e '.[dev]'
	touch $(STAMP)

lint: $(STAMP)
	$(VENV)/bin/ruff check .

test: $(STAMP)  # the tests run on every core (pytest-xdist); TEST_WORKERS=0 runs them in this process
	$(VENV)/bin/ruff check .
	$(VENV)/bin/pytest -n $(TEST_WORKERS) --dist worksteal

test-fast: $(STAMP)  # everything but the end-to-end pipelines (marked slow)
	$(VENV)/bin/pytest -n $(TEST_WORKERS) --dist worksteal -m "not slow"

# ---- the case studies --------------------------------------------------------------------------
# A case is a pipeline file, pipelines/<case>.yaml or examples/<case>.yaml, whose `case:` section says how it is
# run and shown (reachcli/run/case.py); adding one adds its targets here. `reach run` walks the stage graph
# (reachcli/run/graph.py) and remakes only what is stale: a stage whose config sections or input files changed.
#   make <case>                    the pipeline into artifacts/<case>/<profile>[-seed<N>] (PROFILE=, SEED=, DEVICE=)
#   make artifacts/<case>/<folder>/<file>  one file and what it needs (a folder <profile>-seed<N> runs --seed N)
#   make <case>-compare, <case>-ablation   the paper's Tables II and III for a case
CASES := $(sort $(basename $(notdir $(wildcard pipelines/*.yaml examples/*.yaml))))
CONFIG_OF = $(firstword $(wildcard pipelines/$(1).yaml examples/$(1).yaml))
RUN_OF = --config $(call CONFIG_OF,$(1)) --profile $(PROFILE) --device $(DEVICE) $(if $(SEED),--seed $(SEED))

.PHONY: $(CASES) $(addsuffix -compare,$(CASES)) $(addsuffix -ablation,$(CASES)) FORCE
FORCE:

$(CASES): | $(STAMP)
	$(REACH) run $(call RUN_OF,$@)

$(addsuffix -compare,$(CASES)): %-compare: | $(STAMP)  # Table II: make drone2d-compare
	$(REACH) compare $(call RUN_OF,$*)

$(addsuffix -ablation,$(CASES)): %-ablation: | $(STAMP)  # Table III: make drone2d-ablation, quadrotor-ablation
	$(REACH) ablation $(call RUN_OF,$*)

artifacts/%: FORCE | $(STAMP)
	$(REACH) run --device $(DEVICE) artifacts/$*

clean-artifacts:
	rm -rf artifacts/*/$(PROFILE)
