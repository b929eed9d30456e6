"""Shared test set-up: deterministic hypothesis profile, structlog to stderr at warning."""

from __future__ import annotations

import os

from hypothesis import HealthCheck, settings

from firmware_shims.logs import configure_logging

settings.register_profile(
    "ci",
    max_examples=int(os.environ.get("HYPOTHESIS_EXAMPLES", "200")),
    derandomize=True,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.load_profile("ci")
configure_logging("console", "warning")
