"""docs/difficulty.md's python blocks run as written, against the small dataset tests/test_docs.py
gives the docs (three hand-made logs, ingested as ``DS``)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from bcsac.ingest.formats import write_mcap
from bcsac.ingest.pipeline import ingest
from tests.logs import make_log

DOC = Path(__file__).resolve().parents[2] / "docs" / "difficulty.md"


def test_difficulty_doc_blocks_run(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    logs = tmp_path / "logs"
    logs.mkdir()
    for i in range(3):
        write_mcap(make_log(log_id=f"L{i}", vehicle_id=f"veh-{i}"), logs / f"{i}.mcap")
    ingest(logs, tmp_path / "DS")
    monkeypatch.chdir(tmp_path)
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(), re.S)
    assert blocks
    for k, code in enumerate(blocks):
        exec(compile(code, f"docs/difficulty.md block {k + 1}", "exec"), {"__name__": "__doc__"})
