"""Shared fixtures: hand-built logs with known motion, the path of the real samples, and a small
synthetic dataset with expert actions for the simulator (built once per session)."""

from __future__ import annotations

from pathlib import Path

import pytest

from bcsac.ingest.config import IngestConfig
from bcsac.ingest.pipeline import ingest
from bcsac.inverse_dynamics.pipeline import infer_actions
from bcsac.schema import RawLog
from bcsac.synth import SynthConfig
from bcsac.synth.corpus import write_corpus
from tests.logs import make_log

REALDATA = Path(__file__).resolve().parents[1].parent / "shared" / "realdata"
AV2_DIR = REALDATA / "av2"
SIM_SYNTH = SynthConfig(seed=3, num_logs=3, minutes=0.4)
"""Three 24 s logs: 4 train and 2 test segments of 10 s, with road edges, lanes and lights."""
SIM_INGEST = IngestConfig(max_agents=16)


@pytest.fixture
def straight_log() -> RawLog:
    return make_log()


@pytest.fixture
def av2_dir() -> Path:
    if not AV2_DIR.is_dir():
        pytest.skip("../shared/realdata/av2 is absent")
    return AV2_DIR


@pytest.fixture(scope="session")
def sim_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder holding ``logs/`` and ``DS/``: the ingested synthetic dataset with its ``actions``
    table (ego actions). About 2 s, once per session; treat it as read-only."""
    root = tmp_path_factory.mktemp("sim")
    write_corpus(root / "logs", SIM_SYNTH, "mcap")
    ingest(root / "logs", root / "DS", SIM_INGEST)
    infer_actions(root / "DS")
    return root


@pytest.fixture(scope="session")
def sim_ds(sim_root: Path) -> Path:
    """The dataset folder of :func:`sim_root`."""
    return sim_root / "DS"
