# One entry point for install, tests, benchmarks and the demo.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
TORCH := torch==2.13.0

.PHONY: install test test-fast typecheck bench demo lint params clean

install: $(STAMP)

$(STAMP): setup.py setup.cfg
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade 'pip>=24' 'setuptools<80' wheel
	# torch first and pinned: an unpinned torch pulls a multi-GB CUDA build.
	$(PY) -m pip install -q $(TORCH)
	$(PY) -m pip install -q -e '.[ros,dev,posegraph,openvino]' $(TORCH)
	touch $(STAMP)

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
