# One entry point for install, tests, benchmarks and the demo.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# The interface package is built into the venv after it (see `interfaces` below).
IFACE_STAMP := $(VENV)/.interfaces-built
# Exact versions of everything the development venv holds (pip constraints, `make lock`).
LOCK := requirements/lock.txt
EXTRAS := ros,dev,posegraph,openvino,int8,onnx,interfaces,fleet
TORCH := torch==2.13.0

.PHONY: install interfaces lock test test-fast test-random mutants typecheck bench demo lint params clean

install: $(STAMP) $(IFACE_STAMP)

# The typed messages (interfaces/dad_ros_interfaces): colcon from the venv builds them against
# the ROS wheels and installs them into .venv itself (site-packages, lib, share), so the node
# and the tests import them with nothing to source. Rebuilt when a definition changes.
IFACE_SOURCES := $(wildcard interfaces/*.cmake interfaces/dad_ros_interfaces/*.txt \
	interfaces/dad_ros_interfaces/*.xml interfaces/dad_ros_interfaces/msg/*.msg \
	interfaces/dad_ros_interfaces/srv/*.srv)
interfaces: $(IFACE_STAMP)
$(IFACE_STAMP): $(STAMP) $(IFACE_SOURCES) scripts/build_interfaces.py
	$(PY) scripts/build_interfaces.py
	touch $(IFACE_STAMP)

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

# The property tests with fresh random examples (hypothesis profile 'random'); `make test`
# always runs them on the fixed, derandomised 'ci' examples.
test-random: install
	HYPOTHESIS_PROFILE=random $(PY) -m pytest -q -m 'not slow and not ros' \
		$$(grep -l '@given' test/test_*.py)

# Mutation testing (a bench run, not part of `make test`): one mutmut run per scope, one worker,
# MUTANTS_TIMEOUT seconds per scope; MUTANTS="poses losses" picks scopes. See docs/testing.md.
mutants: install
	$(PY) scripts/mutants.py $(MUTANTS)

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
