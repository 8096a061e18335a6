# reach: one target per case study; every stage is a file target under artifacts/<case>/<profile>/.
PROFILE ?= cpu
DEVICE ?= cpu
SEED ?=
TEST_WORKERS ?= auto# pytest-xdist workers: one per core
PYTHON ?= python3
VENV := .venv
REACH := $(VENV)/bin/reach
STAMP := $(VENV)/.installed

.PHONY: install test test-fast lint drone2d quadrotor f1tenth pubsub dubins3d clean-artifacts help FORCE
.SECONDARY:

help:
	@echo "make install | test | test-fast | drone2d | drone2d-ablation | quadrotor | pubsub | dubins3d | f1tenth"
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
# Pattern rules over artifacts/<case>/<profile>/: the case names its config (pipelines/<case>.yaml, or
# CONFIG_<case>) and the profile is the folder's name, so `make artifacts/pubsub/smoke/boot.h5` works
# whatever PROFILE says. A folder named <profile>-seed<N> runs that profile with --seed N (make drone2d
# SEED=1). Each stage depends on its stamp <folder>/.config/<stage>, which `reach stamp` rewrites only
# when the config sections that stage reads change (reachcli/pipeline.py): editing the verify section
# reruns verify and plot, not gen-mpc and training. The venv is an order-only prerequisite.
.SECONDEXPANSION:
CASES := drone2d quadrotor pubsub dubins3d
GT_CASES := drone2d pubsub dubins3d# cases with a ground truth (grid or decomposition); the quadrotor has none
CONFIG_dubins3d := examples/dubins3d.yaml
CONFIG_OF = $(or $(CONFIG_$(1)),pipelines/$(1).yaml)
DIR = artifacts/$(1)/$(PROFILE)$(if $(SEED),-seed$(SEED))
CASE = $(firstword $(subst /, ,$*))
PD = $(word 2,$(subst /, ,$*))
PROF = $(firstword $(subst -seed, ,$(PD)))
RUN = --config $(call CONFIG_OF,$(CASE)) --profile $(PROF) --device $(DEVICE) \
  $(if $(word 2,$(subst -seed, ,$(PD))),--seed $(word 2,$(subst -seed, ,$(PD))))
CFG = artifacts/%/.config
HAS_GT = $$(if $$(filter $$(firstword $$(subst /, ,$$*)),$(GT_CASES)),artifacts/$$*/groundtruth.h5)
GT_ARG = $(if $(filter $(CASE),$(GT_CASES)),--ground-truth artifacts/$*/groundtruth.h5)
PLOT_drone2d = --labels artifacts/$*/boot.h5 --x z --y vz --fix K=12
PLOT_quadrotor = --x px --y py --slice all --rollouts 16
PLOT_pubsub = --x x0 --y x1 --slice all
PLOT_dubins3d = --x x --y y --slice all --rollouts 12
PLOT_f1tenth = --x x --y y --slice all --rollouts 12

$(CASES): %: $$(call DIR,%)/verify.json $$(call DIR,%)/plots/training.png
	@$(REACH) summary $(call DIR,$@)

FORCE:

$(CFG)/gen-mpc $(CFG)/bootstrap $(CFG)/pretrain $(CFG)/curriculum $(CFG)/refine $(CFG)/finetune \
$(CFG)/ground-truth $(CFG)/verify $(CFG)/plot $(CFG)/filter: FORCE | $(STAMP)
	@$(REACH) stamp artifacts/$* $(RUN)

artifacts/%/mpc.h5: $(CFG)/gen-mpc | $(STAMP)
	$(REACH) gen-mpc $(RUN) --out $@

artifacts/%/boot.h5: artifacts/%/mpc.h5 $(CFG)/bootstrap | $(STAMP)
	$(REACH) bootstrap $(RUN) --input $< --out $@

artifacts/%/pretrain.pt: artifacts/%/boot.h5 $(CFG)/pretrain | $(STAMP)
	$(REACH) pretrain $(RUN) --input $< --out $@

artifacts/%/curriculum.pt: artifacts/%/pretrain.pt artifacts/%/boot.h5 $(CFG)/curriculum | $(STAMP)
	$(REACH) curriculum $(RUN) --checkpoint $< --input artifacts/$*/boot.h5 --out $@

artifacts/%/finetune.pt: artifacts/%/curriculum.pt $(CFG)/finetune | $(STAMP)
	$(REACH) finetune $(RUN) --checkpoint $< --out $@

artifacts/%/groundtruth.h5: $(CFG)/ground-truth | $(STAMP)
	$(REACH) ground-truth $(RUN) --out $@

artifacts/%/verify.json: artifacts/%/finetune.pt $(HAS_GT) $(CFG)/verify | $(STAMP)
	$(REACH) verify $(RUN) --checkpoint $< $(GT_ARG) --out $@

artifacts/%/plots/training.png: artifacts/%/verify.json $(CFG)/plot | $(STAMP)
	$(REACH) plot $(RUN) --checkpoint artifacts/$*/finetune.pt --verify $< $(GT_ARG) \
	  $(PLOT_$(CASE)) --out artifacts/$*/plots

%-compare: $$(call DIR,%)/verify.json  # the paper's Table II for a case: make drone2d-compare
	$(REACH) compare --config $(call CONFIG_OF,$*) --profile $(PROFILE) $(if $(SEED),--seed $(SEED))

%-ablation: $$(call DIR,%)/boot.h5  # the paper's Table III for a case: make drone2d-ablation, quadrotor-ablation
	$(REACH) ablation --config $(call CONFIG_OF,$*) --profile $(PROFILE) $(if $(SEED),--seed $(SEED))

# ---- F1TENTH: the pipeline, then the learned value as a safety filter ----------------------------
F1 = $(call DIR,f1tenth)
f1tenth: $(F1)/verify.json $(F1)/plots/training.png $(F1)/filter.json
	@$(REACH) summary $(F1)

artifacts/%/filter.json: artifacts/%/finetune.pt artifacts/%/verify.json $(CFG)/filter | $(STAMP)
	$(REACH) filter $(RUN) --out $@  # filter.model picks the checkpoint (finetune: with its verify.json)

clean-artifacts:
	rm -rf artifacts/*/$(PROFILE)
