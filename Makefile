# One entry point for install, tests, benchmarks and the demo.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# Exact versions of everything the development venv holds (pip constraints, `make lock`).
LOCK := requirements/lock.txt
EXTRAS := ros,dev,posegraph,openvino,fleet
TORCH := torch==2.13.0

.PHONY: install lock test test-fast typecheck bench demo lint params clean

install: $(STAMP)

# Every package comes from the lock, so a fresh clone gets the versions CI passed with, not
# whatever the index serves that day. torch goes first: an unpinned one pulls a CUDA build.
$(STAMP): setup.py setup.cfg $(LOCK)
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q -c $(LOCK) pip setuptools wheel
	$(PY) -m pip install -q -c $(LOCK) torch
	$(PY) -m pip install -q -c $(LOCK) -e '.[$(EXTRAS)]'
	$(PY) -m pip check
	touch $(STAMP)

# Refresh the lock on purpose (a reviewed change, never a side effect of install): a throw-away
# venv takes the newest versions setup.py's ranges allow, and its freeze becomes the lock.
LOCK_VENV := build/lock-venv
lock:
	rm -rf $(LOCK_VENV)
	$(PYTHON) -m venv $(LOCK_VENV)
	$(LOCK_VENV)/bin/python -m pip install -q --upgrade pip 'setuptools<80' wheel
	$(LOCK_VENV)/bin/python -m pip install -q $(TORCH)
	$(LOCK_VENV)/bin/python -m pip install -q '.[$(EXTRAS)]' $(TORCH)
	$(LOCK_VENV)/bin/python -m pip check
	$(LOCK_VENV)/bin/python scripts/write_lock.py $(LOCK)
	rm -rf $(LOCK_VENV)
	@echo "$(LOCK) refreshed: review the diff, run make clean test, commit it"

# The full suite, as CI runs it: lint and type check first, then every test (slowest 15 listed).
test: lint typecheck
	$(PY) -m pytest -q --durations=15 test

# The lane to run while developing: unit tests only (no rclpy graph, no training or replays,
# i.e. not marked `ros` or `slow`), well under a minute.
test-fast: install
	$(PY) -m pytest -q -m 'not slow and not ros' test

typecheck: install
	$(PY) -m mypy

bench: install
	for b in bench/*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

# The demo: synthetic forests, DAD training, WildCross tables, live vpr_node loop closures.
demo: install
	$(PY) scripts/demo.py $(DEMO_ARGS)

lint: install
	$(PY) -m ruff check dad_ros test bench scripts

# Regenerate params/vpr_node.yaml, params/train.yaml and the docs/node.md parameter table from
# NodeConfig and TrainConfig (test/test_params.py fails while they differ).
params: install
	$(PY) -m dad_ros.params

clean:
	rm -rf $(VENV) build install log .pytest_cache
