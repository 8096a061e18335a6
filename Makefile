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
# Pattern rules: the profile is the directory name, so `make artifacts/drone2d/smoke/boot.h5` works
# whatever PROFILE says. The venv is an order-only prerequisite: reinstalling redoes no stage.
# A folder named <profile>-seed<N> runs that profile with --seed N (make drone2d SEED=1).
D2 := artifacts/drone2d/$(PROFILE)$(if $(SEED),-seed$(SEED))
PROF = $(firstword $(subst -seed, ,$*))
RUN = --config pipelines/drone2d.yaml --profile $(PROF) --device $(DEVICE) \
  $(if $(word 2,$(subst -seed, ,$*)),--seed $(word 2,$(subst -seed, ,$*)))

drone2d: $(D2)/verify.json $(D2)/plots/training.png
	@$(REACH) summary $(D2)

artifacts/drone2d/%/mpc.h5: pipelines/drone2d.yaml | $(STAMP)
	$(REACH) gen-mpc $(RUN) --out $@

artifacts/drone2d/%/boot.h5: artifacts/drone2d/%/mpc.h5 pipelines/drone2d.yaml | $(STAMP)
	$(REACH) bootstrap $(RUN) --input $< --out $@

artifacts/drone2d/%/pretrain.pt: artifacts/drone2d/%/boot.h5 pipelines/drone2d.yaml | $(STAMP)
	$(REACH) pretrain $(RUN) --input $< --out $@

artifacts/drone2d/%/curriculum.pt: artifacts/drone2d/%/pretrain.pt artifacts/drone2d/%/boot.h5 | $(STAMP)
	$(REACH) curriculum $(RUN) --checkpoint $< \
	  --input artifacts/drone2d/$*/boot.h5 --out $@

artifacts/drone2d/%/finetune.pt: artifacts/drone2d/%/curriculum.pt | $(STAMP)
	$(REACH) finetune $(RUN) --checkpoint $< --out $@

artifacts/drone2d/%/groundtruth.h5: pipelines/drone2d.yaml | $(STAMP)
	$(REACH) ground-truth $(RUN) --out $@

artifacts/drone2d/%/verify.json: artifacts/drone2d/%/finetune.pt artifacts/drone2d/%/groundtruth.h5 | $(STAMP)
	$(REACH) verify $(RUN) --checkpoint $< \
	  --ground-truth artifacts/drone2d/$*/groundtruth.h5 --out $@

artifacts/drone2d/%/plots/training.png: artifacts/drone2d/%/verify.json | $(STAMP)
	$(REACH) plot $(RUN) \
	  --checkpoint artifacts/drone2d/$*/finetune.pt --verify $< --ground-truth artifacts/drone2d/$*/groundtruth.h5 \
	  --labels artifacts/drone2d/$*/boot.h5 --x z --y vz --fix K=12 --out artifacts/drone2d/$*/plots

drone2d-ablation: $(D2)/boot.h5 $(D2)/groundtruth.h5
	$(VENV)/bin/python benchmarks/ablation.py --profile $(PROFILE) $(if $(SEED),--seed $(SEED))

# ---- case studies of later issues ----------------------------------------------------------
quadrotor f1tenth pubsub:
	@echo "make $@: this case study is not built yet (see the open issues)"; exit 2

clean-artifacts:
	rm -rf artifacts/*/$(PROFILE)
