# ccw-trail: causal concept explanations of an extended-trail F-16 policy on JSBSim.
SHELL := bash
.SHELLFLAGS := -eu -o pipefail -c
.DELETE_ON_ERROR:
.DEFAULT_GOAL := help
MAKEFLAGS += --warn-undefined-variables --no-builtin-rules

# A Python 3.11 to build the venv with: python3.11 if on PATH, else python3 (checked below).
PYTHON_BOOT ?= $(shell command -v python3.11 2>/dev/null || echo python3)
## Variables: PROFILE (smoke|default|paper), TORCH_SPEC (the CPU torch wheel installed first)
## make debrief: RUN=<head>-<regime>-s<seed>, FLIGHT=<held-out seed>, WHATIF="Lag@40:10,Dive@70:5" (default
##   profile; on smoke: make debrief PROFILE=smoke FLIGHT=10001 WHATIF="Lag@5:3"); make list shows them all
## PARALLEL=local|ray: where ccwnet's and evaluate's runs go (ray: the cluster RAY_ADDRESS names, else a local Ray)
## SET="key=value ...": change settings of PROFILE for this run, e.g. make ccwnet SET="ccwnet.train.epochs=40";
##   its data go to their own folder, data/<profile>+<what changed> (every stage runs there once)
PROFILES := smoke default paper
PROFILE ?= default
TORCH_SPEC ?= torch==2.13.0
RUN ?=
FLIGHT ?=
WHATIF ?=
PARALLEL ?= local
SET ?=
# What a user types reaches the shell as text only: each variable is taken unexpanded (a
# `$(shell ...)` in a value stays text), the shell gets it single-quoted (quote below) and SET
# reaches Python through the environment, so that no value can break out of its quotes.
USER_VARIABLES := PROFILE TORCH_SPEC RUN FLIGHT WHATIF PARALLEL SET
$(foreach v,$(USER_VARIABLES),$(eval override $(v) := $$(value $(v))))
export PARALLEL
export CCW_SET := $(SET)
quote = '$(subst ','\'',$(1))'
VENV := .venv
PY := $(VENV)/bin/python

# PROFILE must be exactly one known name: data/$(PROFILE) is what `clean` deletes.
ifneq ("$(PROFILE)","$(firstword $(filter $(PROFILES),$(PROFILE)))")
$(error PROFILE='$(PROFILE)' is not a profile; use one of: $(PROFILES))
endif
ifeq ($(PROFILE),)
$(error PROFILE is empty; use one of: $(PROFILES))
endif
BACKENDS := local ray
ifneq ("$(PARALLEL)","$(firstword $(filter $(BACKENDS),$(PARALLEL)))")
$(error PARALLEL='$(PARALLEL)' is not a backend; use one of: $(BACKENDS))
endif
ifeq ($(strip $(SET)),)
DATA := data/$(PROFILE)
else ifeq ($(wildcard $(PY)),)
$(error SET needs the virtual environment: run make venv first)
else
DATA := $(shell CCW_SET=$(call quote,$(SET)) $(PY) -m pipeline.infra.provenance --profile $(PROFILE) --folder 2>&1 || echo FAILED)
ifneq ($(filter FAILED,$(DATA)),)
$(error SET: $(filter-out FAILED,$(DATA)))
endif
endif

# Provenance stamps (pipeline/infra/provenance.py): each stage's settings, code and library versions.
# They are refreshed (rewritten only when their content changes) before Make plans, so that a
# stage whose settings or code changed is out of date; `make -n` plans with them too.
STAMP = $(DATA)/provenance/$(1).json
PIPELINE_GOALS := all expert rollouts labels donors ccwnet evaluate report debrief data/%
ifneq ($(filter $(PIPELINE_GOALS),$(MAKECMDGOALS)),)
ifneq ($(wildcard $(PY)),)
STAMPED := $(shell CCW_SET=$(call quote,$(SET)) $(PY) -m pipeline.infra.provenance --profile $(PROFILE) --data $(DATA) 2>&1 || echo FAILED)
ifneq ($(filter FAILED,$(STAMPED)),)
$(error $(filter-out FAILED,$(STAMPED)))
endif
endif
endif

EXPERT := $(DATA)/expert/policy.zip
ROLLOUTS := $(DATA)/rollouts.parquet
LABELS := $(DATA)/labels.parquet
DONORS := $(DATA)/donors/donors.parquet
CCWNET := $(DATA)/ccwnet/runs.parquet
EVALUATE := $(DATA)/eval/metrics.parquet
REPORT := $(DATA)/report/REPORT.md
STAGE = $(PY) -m pipeline.stages $(1) --profile $(PROFILE) --data $(DATA)

.PHONY: help all list verify check-reproduction test test-unit lint bench teacher-eval clean venv expert rollouts labels donors ccwnet evaluate report debrief

help: ## Show this help
	@grep -hE '^[a-zA-Z_-]+:.*## ' $(MAKEFILE_LIST) | awk -F':.*## ' '{printf "  %-12s %s\n", $$1, $$2}'
	@grep -hE '^## ' $(MAKEFILE_LIST) | sed 's/^## /  /'

venv: $(VENV)/.installed ## Create .venv: pinned CPU torch first, then the project with [dev]

$(VENV)/.installed: pyproject.toml
	@$(PYTHON_BOOT) -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))' 2>/dev/null || \
	  { echo "make venv: needs Python 3.11 (set PYTHON_BOOT=/path/to/python3.11); '$(PYTHON_BOOT)' is $$($(PYTHON_BOOT) --version 2>&1 || echo 'not a Python')" >&2; exit 1; }
	$(PYTHON_BOOT) -m venv $(VENV)
	$(VENV)/bin/pip install --quiet --upgrade pip
	$(VENV)/bin/pip install --quiet $(call quote,$(TORCH_SPEC))
	$(VENV)/bin/pip install --quiet -e ".[dev]"
	touch $@

all: $(REPORT) ## The whole pipeline on PROFILE: expert -> rollouts -> labels -> donors -> ccwnet -> evaluate -> report
	@$(PY) -m pipeline.reporting.verify --profile $(PROFILE) --data $(DATA) --quiet
	@$(call STAGE,report) --show

list: | $(VENV)/.installed ## The stages, and per data folder: its stages' state, runs, held-out flights and debriefs
	@$(PY) -m pipeline.reporting.listing

check-reproduction: | $(VENV)/.installed ## Which artifacts of PROFILE equal the digests recorded in reproduction/<profile>.json
	@$(PY) -m pipeline.reporting.reproduction --profile $(PROFILE) --data $(DATA)

verify: | $(VENV)/.installed ## Check every artifact of PROFILE against the SHA-256 its stage's record holds
	@$(PY) -m pipeline.reporting.verify --profile $(PROFILE) --data $(DATA)

# A stamp the refresh above could not write yet (no venv when Make started).
$(DATA)/provenance/%.json: | $(VENV)/.installed
	$(PY) -m pipeline.infra.provenance --profile $(PROFILE) --data $(DATA) --stage $*

expert: $(EXPERT) ## Train the RL expert: BC + DAgger from the lookahead planner, then PPO-Lagrangian
$(EXPERT): $(call STAMP,expert) | $(VENV)/.installed
	$(call STAGE,expert)

rollouts: $(ROLLOUTS) ## Fly the frozen expert and log every step to rollouts.parquet
$(ROLLOUTS): $(EXPERT) $(call STAMP,rollouts) | $(VENV)/.installed
	$(call STAGE,rollouts)

labels: $(LABELS) ## Label Lead/Lag and Climb/Dive from geometry; split by episode
$(LABELS): $(ROLLOUTS) $(call STAMP,labels) | $(VENV)/.installed
	$(call STAGE,labels)

donors: $(DONORS) ## Match once per dataset: the cross-fitting folds and donor pools every CCW-Net run shares
$(DONORS): $(ROLLOUTS) $(LABELS) $(call STAMP,donors) | $(VENV)/.installed
	$(call STAGE,donors)

ccwnet: $(CCWNET) ## Train CCW-Net: every head x regime (baseline, causal) x seed
$(CCWNET): $(ROLLOUTS) $(LABELS) $(DONORS) $(call STAMP,ccwnet) | $(VENV)/.installed
	$(call STAGE,ccwnet)

evaluate: $(EVALUATE) ## Test metrics of every run; closed-loop flights against the expert, explained; H5 interventions
$(EVALUATE): $(CCWNET) $(EXPERT) $(LABELS) $(DONORS) $(call STAMP,evaluate) | $(VENV)/.installed
	$(call STAGE,evaluate)

report: $(REPORT) ## REPORT.md and figures from the parquet files alone (tables 3-4, closed loop, H1-H5)
$(REPORT): $(EXPERT) $(CCWNET) $(EVALUATE) $(call STAMP,report) | $(VENV)/.installed
	$(call STAGE,report)

debrief: $(EVALUATE) | $(VENV)/.installed ## One explained flight as a Tacview replay (flight.acmi) and a debrief, with what-if flights
	$(call STAGE,debrief) $(if $(RUN),--run $(call quote,$(RUN))) $(if $(FLIGHT),--flight $(call quote,$(FLIGHT))) $(if $(WHATIF),--whatif $(call quote,$(WHATIF)))

test: $(VENV)/.installed ## Run the whole test suite, on both cores (the smoke chain built once, shared)
	$(PY) -m pytest -q -n 2 --dist worksteal

test-unit: $(VENV)/.installed ## Run the tests that need neither the smoke chain nor slow flights
	$(PY) -m pytest -q -n 2 --dist worksteal -m "not slow and not chain"

lint: $(VENV)/.installed ## ruff: the lint rules, and the formatter's check (ruff format . fixes it)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

bench: $(VENV)/.installed ## Env vs bare JSBSim; rollout samples/s, parallel efficiency; CCW-Net step costs; planner decisions/s
	$(PY) -m bench.env_speed
	$(PY) -m bench.rollout_speed
	$(PY) -m bench.ccwnet_speed
	$(PY) -m bench.planner_speed

teacher-eval: $(VENV)/.installed ## Teacher and planner over 20 held-out flights and the hand-written plans: the task (chase autothrottle), then the paper's fixed throttle
	$(PY) -m pipeline.reporting.teacher_eval --episodes 20
	$(PY) -m pipeline.reporting.teacher_eval --episodes 20 --env-set chase_autothrottle=false

clean: ## Remove the artifacts of PROFILE (data/<PROFILE>/ only; with SET, that run's folder only), unless a run is writing there
	@if [ -x $(PY) ]; then $(PY) -m pipeline.infra.lock --doing "make clean" $(call quote,$(DATA)); fi
	rm -rf -- $(DATA)/
