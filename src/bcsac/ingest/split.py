"""Deterministic train/test split by (vehicle, day), so one vehicle-day never straddles splits."""

from __future__ import annotations

import hashlib


def split_unit_fraction(vehicle_id: str, day: str, salt: str) -> float:
    """Uniform number in [0, 1) from SHA-256 of ``salt|vehicle_id|day``."""
    digest = hashlib.sha256(f"{salt}|{vehicle_id}|{day}".encode()).digest()
    return int.from_bytes(digest[:8], "big") / 2.0**64


def assign_split(vehicle_id: str, day: str, test_fraction: float, salt: str) -> str:
    """``"test"`` for a ``test_fraction`` share of (vehicle, day) pairs, else ``"train"``."""
    return "test" if split_unit_fraction(vehicle_id, day, salt) < test_fraction else "train"
