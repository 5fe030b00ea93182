"""Shared fixtures and settings for the test suite."""

from __future__ import annotations

import os

import pytest
from hypothesis import settings

# Two cores on CI: keep torch from oversubscribing when tests spawn subprocesses.
os.environ.setdefault('OMP_NUM_THREADS', '2')
# `auto` picks OpenVINO on AVX2 CPUs (dad_ros.model.policy): keep the suite on torch on every
# CPU, so tests that rely on auto = torch (bit-exact fp32) hold anywhere; the policy's own
# tests pass flags and availability explicitly.
os.environ.setdefault('DAD_ROS_AUTO_OPENVINO', '0')

# The property tests run on a fixed set of examples by default, in CI and in `make test` alike
# (a red run is a regression, not a new random draw). `make test-random` sets
# HYPOTHESIS_PROFILE=random: fresh random examples (500 where a test sets no count of its own).
settings.register_profile('ci', derandomize=True, database=None)
settings.register_profile('random', derandomize=False, max_examples=500, database=None)
settings.load_profile(os.environ.get('HYPOTHESIS_PROFILE', 'ci'))


@pytest.fixture(autouse=True, scope='session')
def _private_cache_dir(tmp_path_factory: pytest.TempPathFactory) -> None:
    """OpenVINO conversions made by tests go to a temporary cache, not the user's."""
    os.environ['XDG_CACHE_HOME'] = str(tmp_path_factory.mktemp('xdg-cache'))


@pytest.fixture(autouse=True)
def _seed() -> None:
    """Every test starts from the same random state."""
    import random

    import numpy as np

    random.seed(0)
    np.random.seed(0)


# The session's PostgreSQL server and a fresh fleet map database per test (test/fleet_support).
from fleet_support import fleet_server, fleet_uri  # noqa: E402, F401
