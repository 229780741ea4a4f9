# qrainbow-jax: every target creates the virtual environment first if it is missing.
# Python 3.12 is preferred (jax >= 0.11 there); plain python3 (>= 3.11) is the fallback.
SHELL := /bin/bash
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# package extras installed into .venv; `make venv EXTRAS=dev,smax,gpu` adds jax's CUDA 12 wheels
EXTRAS ?= dev,smax,sweep
export JAX_COMPILATION_CACHE_DIR ?= $(CURDIR)/.cache/jax

# A python3.12 that runs (a pyenv shim may exist without the version being active), else python3.
BASE_PYTHON ?= $(shell \
	if python3.12 -c 'import sys' >/dev/null 2>&1; then echo python3.12; \
	elif command -v pyenv >/dev/null 2>&1 && v=$$(pyenv versions --bare 2>/dev/null | grep -m1 '^3\.12') \
	     && [ -x "$$(pyenv root)/versions/$$v/bin/python3.12" ]; then echo "$$(pyenv root)/versions/$$v/bin/python3.12"; \
	else echo python3; fi)

.PHONY: venv test test-slow test-all lint format bench bench-train bench-smax train scripted \
	check-dynamics smac-quick smac-curves report reproduce clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	@test -x $(PY) || $(BASE_PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[$(EXTRAS)]'
	@touch $(STAMP)

# Two workers (one per core), whole files per worker so module fixtures compile once, in
# collection order (tests/conftest.py puts the long modules first) rather than xdist's
# most-tests-first order, so no long file starts last.
test: $(STAMP)
	$(PY) -m pytest -q -n 2 --dist loadfile --no-loadscope-reorder

test-slow: $(STAMP)
	$(PY) -m pytest -q -m slow

test-all: $(STAMP)
	$(PY) -m pytest -q -m ''

lint: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .

format: $(STAMP)
	$(PY) -m ruff format .
	$(PY) -m ruff check --fix .

# Environment, learner, end-to-end training and SMAX throughput (results in benchmarks/results/,
# tables: make report writes docs/results.md). About an hour on 2 cores; bench-train /
# bench-smax run one part.
bench: $(STAMP)
	$(PY) -m benchmarks.env_bench
	$(PY) -m benchmarks.learner_bench
	$(PY) -m benchmarks.train_bench --seeds 1 8 64 --chunk 30 --reps 2 --profile --updates-per-iteration none 2.75
	$(PY) -m benchmarks.smax_bench
	$(PY) -m benchmarks.report

# End-to-end training and SMAX throughput: slow on 2 cores (see README, Known gaps).
bench-train: $(STAMP)
	$(PY) -m benchmarks.train_bench --seeds 1 8 64 --chunk 30 --reps 2 --profile --updates-per-iteration none 2.75

bench-smax: $(STAMP)
	$(PY) -m benchmarks.smax_bench

report: $(STAMP)
	$(PY) -m benchmarks.report --write docs/results.md

# The main job: Qrainbow on 4R-SmallEmpty, one seed, then a 20-episode evaluation beside the
# random and scripted policies, recorded in benchmarks/results/make_train.json. 4R-SmallEmpty is
# the paper scenario that learns within minutes on 2 cores; 4L-SmallEmpty needs the reference
# budget (make reproduce).
TRAIN_SCENARIO ?= 4R-SmallEmpty
TRAIN_STEPS ?= 24000
train: $(STAMP)
	@started=$$(date +%s.%N); run=runs/make_train_$$(date +%Y%m%d-%H%M%S); \
	$(PY) -m experiments.train --scenario $(TRAIN_SCENARIO) --algo qrainbow --steps $(TRAIN_STEPS) \
		--eval-every 0 --out $$run && \
	$(PY) -m benchmarks.make_train_record $$run --started $$started

# The paper's robot claim at the reference budget: Qrainbow against independent DQN on
# 4L-SmallEmpty, 160k decisions, 5 seeds each (hours on 2 cores; resumable: rerun to continue).
reproduce: $(STAMP)
	$(PY) -m experiments.compare --scenario 4L-SmallEmpty --algos qrainbow,iql_sim --seeds 5 \
		--steps 160000

scripted: $(STAMP)
	$(PY) -m experiments.evaluate_scripted --scenario 4L-SmallEmpty --episodes 20

smac-quick: $(STAMP)
	$(PY) -m experiments.smac_curves --quick --runs runs/smax_quick --out runs/smax_quick

smac-curves: $(STAMP)
	$(PY) -m experiments.smac_curves

check-dynamics: $(STAMP)
	$(PY) -m experiments.check_dynamics

clean:
	rm -rf $(VENV) .cache .pytest_cache .ruff_cache *.egg-info
