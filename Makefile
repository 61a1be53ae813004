# make demo | make test | make lab | make exercises   (each creates .venv on first use)
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
# `pip install torch==2.13.0` takes the CPU wheel; a bare `torch` would pull a multi-GB CUDA build.
TORCH ?= torch==2.13.0
BUDGET ?= $(or $(MINIVITRL_BUDGET),lesson)
# the shipped RAD runs drawn under the demo's curve: the reproduction grid's, cpu-200k once
# its RAD runs are shipped there, cpu-100k until then
REFERENCE ?= $(if $(wildcard results/cpu-200k/cartpole-swingup-rad-s*/metrics.csv),results/cpu-200k,results/cpu-100k)

.PHONY: setup demo test exercises lab bench clean

setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --upgrade pip
	$(PY) -m pip install "$(TORCH)"
	$(PY) -m pip install -e ".[dev]"
	touch $@

# The main job: RAD on cartpole-swingup at the `lesson` budget (about 13 min on 2 idle AVX2 cores) ->
# runs/demo/{metrics.csv,curve.png}; `make demo BUDGET=cpu-10k` is the longer run of results/cpu-10k
# What runs/demo holds is RunFolder's to say (new, restartable, resumable, done, foreign):
# a run there is continued, anything else started (a foreign folder is refused by train).
demo: setup
	case "$$($(PY) -c 'import minivitrl as mv; print(mv.RunFolder("runs/demo").state().name)')" in \
	resumable|done) $(PY) -m minivitrl train --resume --out runs/demo;; \
	*) $(PY) -m minivitrl train --task cartpole-swingup --method rad --seed 1 --budget $(BUDGET) --out runs/demo;; \
	esac
	$(PY) -m minivitrl plot runs/demo --reference $(wildcard $(REFERENCE)/cartpole-swingup-rad-s*) --out runs/demo/curve.png

test: setup
	$(PY) -m pytest tests notebooks solutions --nbval-lax -p no:cacheprovider

# Regenerate exercises/ from solutions/ (tests/test_exercises.py fails when they differ)
exercises: setup
	$(PY) tools/make_exercises.py

# JupyterLab on the repo root: notebooks/, exercises/, solutions/ and docs/ side by side
lab: setup
	$(VENV)/bin/jupyter lab --ServerApp.root_dir="$(CURDIR)" $(if $(filter 0,$(shell id -u)),--allow-root)

bench: setup
	$(PY) -m minivitrl bench

clean:
	rm -rf runs/demo
