"""Training metrics: one JSON row per logging step in ``RUN/metrics.jsonl`` and the same scalars
as TensorBoard event files in ``RUN/tb/`` (``tensorboard --logdir RUN/tb``).

Keys starting with ``time/`` are wall-clock rates; every other value depends only on the seed
and the config. A resumed run first drops the rows past the checkpoint it resumes from, so the
file never holds a step twice.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from torch.utils.tensorboard import SummaryWriter

__all__ = ["METRICS_FILE", "MetricsLog", "read_metrics"]

METRICS_FILE = "metrics.jsonl"


def read_metrics(run: Path | str) -> list[dict[str, Any]]:
    """The rows of ``RUN/metrics.jsonl`` (empty when there are none)."""
    path = Path(run) / METRICS_FILE
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _truncate(path: Path, last_step: int) -> None:
    rows = [r for r in read_metrics(path.parent) if int(r["step"]) <= last_step]
    tmp = path.with_suffix(".tmp")
    tmp.write_text("".join(json.dumps(r) + "\n" for r in rows))
    tmp.replace(path)


class MetricsLog:
    """Appends rows to ``RUN/metrics.jsonl`` and scalars to ``RUN/tb``; ``start_step`` > 0
    (a resumed run) drops what was logged after it."""

    def __init__(self, run: Path, start_step: int = 0) -> None:
        path = run / METRICS_FILE
        if path.is_file():
            _truncate(path, start_step)
        self._file = path.open("a")
        self._tb = SummaryWriter(str(run / "tb"), purge_step=start_step or None)
        self.last: dict[str, Any] = {}

    def write(self, step: int, row: dict[str, float]) -> None:
        clean = {k: (v if math.isfinite(v) else None) for k, v in row.items()}
        self.last = {"step": step, **clean}
        self._file.write(json.dumps(self.last) + "\n")
        self._file.flush()
        for key, value in clean.items():
            if value is not None:
                self._tb.add_scalar(key, value, step)

    def close(self) -> None:
        self._file.close()
        self._tb.close()
