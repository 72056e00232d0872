"""Shared generated logs (module-independent, built once per test session)."""

from __future__ import annotations

import dataclasses

import pytest

from bcsac.schema import RawLog
from bcsac.synth import HazardEvent, SynthConfig, generate_log_with_events

CLEAN = SynthConfig(
    hazard_rate_per_min=0.0, position_noise_m=0.0, heading_noise_rad=0.0, velocity_noise_mps=0.0
)
"""No hazards, no sensor noise: the truth."""


@pytest.fixture(scope="session")
def clean_logs() -> list[tuple[RawLog, list[HazardEvent]]]:
    """Two one-minute noise-free logs without designed hazards."""
    return [generate_log_with_events(CLEAN, i) for i in range(2)]


@pytest.fixture(scope="session")
def hazard_logs() -> list[tuple[RawLog, list[HazardEvent]]]:
    """Three one-minute logs with many designed hazards."""
    cfg = dataclasses.replace(CLEAN, hazard_rate_per_min=6.0)
    return [generate_log_with_events(cfg, i) for i in range(1, 4)]
