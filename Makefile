# reach: one target per case study; every stage is a file target under artifacts/<case>/<profile>/.
PROFILE ?= cpu
DEVICE ?= cpu
SEED ?=
PYTHON ?= python3
VENV := .venv
REACH := $(VENV)/bin/reach
STAMP := $(VENV)/.installed

.PHONY: install test lint drone2d drone2d-ablation quadrotor f1tenth pubsub clean-artifacts help
.SECONDARY:

help:
	@echo "make install | test | drone2d | drone2d-ablation | quadrotor | pubsub | f1tenth  (PROFILE=$(PROFILE) DEVICE=$(DEVICE))"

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

# ---- the case studies --------------------------------------------------------------------------
# Pattern rules over artifacts/<case>/<profile>/: the case names pipelines/<case>.yaml and the
# profile is the folder's name, so `make artifacts/pubsub/smoke/boot.h5` works whatever PROFILE says.
# A folder named <profile>-seed<N> runs that profile with --seed N (make drone2d SEED=1). The venv
# is an order-only prerequisite: reinstalling redoes no stage.
.SECONDEXPANSION:
CASES := drone2d quadrotor pubsub
GT_CASES := drone2d pubsub# cases with a ground truth (grid or decomposition); the quadrotor has none
DIR = artifacts/$(1)/$(PROFILE)$(if $(SEED),-seed$(SEED))
D2 := $(call DIR,drone2d)
CASE = $(firstword $(subst /, ,$*))
PD = $(word 2,$(subst /, ,$*))
PROF = $(firstword $(subst -seed, ,$(PD)))
YAML = pipelines/$$(firstword $$(subst /, ,$$*)).yaml
RUN = --config pipelines/$(CASE).yaml --profile $(PROF) --device $(DEVICE) \
  $(if $(word 2,$(subst -seed, ,$(PD))),--seed $(word 2,$(subst -seed, ,$(PD))))
HAS_GT = $$(if $$(filter $$(firstword $$(subst /, ,$$*)),$(GT_CASES)),artifacts/$$*/groundtruth.h5)
GT_ARG = $(if $(filter $(CASE),$(GT_CASES)),--ground-truth artifacts/$*/groundtruth.h5)
PLOT_drone2d = --labels artifacts/$*/boot.h5 --x z --y vz --fix K=12
PLOT_quadrotor = --x px --y py --slice all --rollouts 16
PLOT_pubsub = --x x0 --y x1 --slice all

$(CASES): %: $$(call DIR,%)/verify.json $$(call DIR,%)/plots/training.png
	@$(REACH) summary $(call DIR,$@)

artifacts/%/mpc.h5: $(YAML) | $(STAMP)
	$(REACH) gen-mpc $(RUN) --out $@

artifacts/%/boot.h5: artifacts/%/mpc.h5 $(YAML) | $(STAMP)
	$(REACH) bootstrap $(RUN) --input $< --out $@

artifacts/%/pretrain.pt: artifacts/%/boot.h5 $(YAML) | $(STAMP)
	$(REACH) pretrain $(RUN) --input $< --out $@

artifacts/%/curriculum.pt: artifacts/%/pretrain.pt artifacts/%/boot.h5 | $(STAMP)
	$(REACH) curriculum $(RUN) --checkpoint $< --input artifacts/$*/boot.h5 --out $@

artifacts/%/finetune.pt: artifacts/%/curriculum.pt | $(STAMP)
	$(REACH) finetune $(RUN) --checkpoint $< --out $@

artifacts/%/groundtruth.h5: $(YAML) | $(STAMP)
	$(REACH) ground-truth $(RUN) --out $@

artifacts/%/verify.json: artifacts/%/finetune.pt $(HAS_GT) | $(STAMP)
	$(REACH) verify $(RUN) --checkpoint $< $(GT_ARG) --out $@

artifacts/%/plots/training.png: artifacts/%/verify.json | $(STAMP)
	$(REACH) plot $(RUN) --checkpoint artifacts/$*/finetune.pt --verify $< $(GT_ARG) \
	  $(PLOT_$(CASE)) --out artifacts/$*/plots

drone2d-ablation: $(D2)/boot.h5 $(D2)/groundtruth.h5
	$(VENV)/bin/python benchmarks/ablation.py --profile $(PROFILE) $(if $(SEED),--seed $(SEED))

# ---- case studies of later issues ----------------------------------------------------------
f1tenth:
	@echo "make $@: this case study is not built yet (see the open issues)"; exit 2

clean-artifacts:
	rm -rf artifacts/*/$(PROFILE)
