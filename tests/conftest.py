"""Shared fixtures: hand-built logs with known motion, and the path of the real samples."""

from __future__ import annotations

from pathlib import Path

import pytest

from bcsac.schema import RawLog
from tests.logs import make_log

REALDATA = Path(__file__).resolve().parents[1].parent / "shared" / "realdata"
AV2_DIR = REALDATA / "av2"


@pytest.fixture
def straight_log() -> RawLog:
    return make_log()


@pytest.fixture
def av2_dir() -> Path:
    if not AV2_DIR.is_dir():
        pytest.skip("../shared/realdata/av2 is absent")
    return AV2_DIR
