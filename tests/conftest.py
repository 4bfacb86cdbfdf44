"""Shared test settings.

Hypothesis runs derandomised (reproducible in CI) with no per-example deadline: the reference
minimiser works in 40-digit arithmetic and its cost is not what these tests are about.
"""

import os

from hypothesis import HealthCheck, settings

settings.register_profile(
    "default",
    deadline=None,
    max_examples=60,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.register_profile("thorough", deadline=None, max_examples=1000)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))
