# Two commands set everything up on a fresh machine:
#   make demo   - the main job on a small embedded default (Meta-World pick-place, 10 demos)
#   make test   - the test suite (the command CI runs)
SHELL := /bin/bash
PYTHON ?= python3.12
VENV ?= .venv
PY := $(VENV)/bin/python
export HF_HUB_OFFLINE ?= 1
export MUJOCO_GL ?= egl
export PYTHONUNBUFFERED := 1
# Sleeping (not spinning) OpenMP threads: with DataLoader workers or any other job on the 2 cores,
# spinning torch threads made training steps 10-40x slower here.
export OMP_WAIT_POLICY ?= PASSIVE

# Demo knobs (override on the command line: make demo DEMO_STEPS=5000)
DEMO_TASK ?= pick-place-v3
DEMO_EPISODES ?= 10
DEMO_STEPS ?= 2000
DEMO_EVAL_EPISODES ?= 10
DEMO_DIR ?= outputs/demo

.PHONY: setup system-deps test test-slow demo bench clean

$(VENV)/.installed: pyproject.toml
	bash .ci/system_deps.sh
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --upgrade --quiet pip
	$(PY) -m pip install --quiet -e ".[test]"
	touch $@

setup: $(VENV)/.installed

test: setup
	$(PY) -m pytest -q

test-slow: setup
	$(PY) -m pytest -q -m slow

demo: setup
	$(PY) -m lerobot_geodiff.demo --task $(DEMO_TASK) --episodes $(DEMO_EPISODES) \
		--steps $(DEMO_STEPS) --eval-episodes $(DEMO_EVAL_EPISODES) --output $(DEMO_DIR)

bench: setup
	$(PY) benchmarks/bench_geometry.py
	$(PY) benchmarks/bench_policy.py

clean:
	rm -rf $(VENV) outputs
