"""Shared fixtures and settings for the test suite."""

from __future__ import annotations

import os

import pytest
from hypothesis import settings

# Two cores on CI: keep torch from oversubscribing when tests spawn subprocesses.
os.environ.setdefault('OMP_NUM_THREADS', '2')

# CI runs the property tests on a fixed set of examples (a red CI is a regression, not a new
# random draw); developers keep hypothesis's random exploration and its example database.
settings.register_profile('ci', derandomize=True, database=None)
if os.environ.get('CI'):
    settings.load_profile('ci')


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
