"""Shared pytest configuration: the helpers on the path, the Hypothesis profiles, one
BLAS thread.

The test folders mirror the package: ``unit/`` (the core, the speed layer
``youla_ref.fast``, ``runs``, the example systems), ``theory/`` (the paper's theory and
the REN certificates as Hypothesis properties), ``figures/`` (figure and table scripts,
tutorials) and ``bench/`` (benchmark smoke tests, marker ``bench``). The helpers they
share stay here in ``tests/`` (``_models.py``, ``_profiles.py``, ``_theory.py``,
``_cartpole.py``, ``random_systems.py``); this file puts ``tests/`` on ``sys.path`` so
that a test in any folder imports them by name (``import random_systems as rs``).

Hypothesis profiles (``HYPOTHESIS_PROFILE``, default "default"; see ``_profiles.py``):
"default" is derandomized, so CI draws the same examples on every run; "thorough" is the
same with ten times the examples; "explore" draws fresh random examples.
"""
import os
import sys
from pathlib import Path

TESTS = str(Path(__file__).resolve().parent)
if TESTS not in sys.path:
    sys.path.insert(0, TESTS)

import youla_ref.fast  # noqa: E402
from hypothesis import HealthCheck, settings  # noqa: E402

from _profiles import THOROUGH, THOROUGH_FACTOR  # noqa: E402

settings.register_profile("default", max_examples=100, deadline=None, derandomize=True,
                          database=None, suppress_health_check=[HealthCheck.too_slow])
settings.register_profile(THOROUGH, settings.get_profile("default"),
                          max_examples=100 * THOROUGH_FACTOR)
settings.register_profile("explore", deadline=None, max_examples=500,
                          suppress_health_check=[HealthCheck.too_slow])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))

youla_ref.fast.configure()      # one BLAS thread, as the figure command runs


import pytest  # noqa: E402


@pytest.fixture(autouse=True)
def _private_cache(tmp_path_factory, monkeypatch):
    """Every test gets its own empty cache folder (``$YOULA_REF_CACHE``), so no test reads
    or writes the user's cached results and training runs."""
    monkeypatch.setenv("YOULA_REF_CACHE", str(tmp_path_factory.mktemp("cache")))
