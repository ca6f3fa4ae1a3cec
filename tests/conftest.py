"""Shared test configuration: the hypothesis profiles.

``ci`` (the default) is derandomised (a run is reproducible), has no deadline
(the machine is shared) and no example database; ``dev`` searches much
longer, for bug hunting: ``HYPOTHESIS_PROFILE=dev python -m pytest
tests/test_fuzz_scenario.py``.
"""

from __future__ import annotations

import os

from hypothesis import HealthCheck, settings

settings.register_profile("ci", derandomize=True, deadline=None, max_examples=25,
                          database=None, print_blob=True,
                          suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("dev", deadline=None, max_examples=2000, database=None,
                          print_blob=True, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
