"""Write a synthetic corpus to disk in one of bcsac's own log formats."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from bcsac.ingest.formats import write_mcap, write_parquet
from bcsac.synth.config import SynthConfig
from bcsac.synth.generate import generate_log

FORMATS = ("mcap", "parquet")


def log_path(out: Path, vehicle_id: str, day: str, log_id: str) -> Path:
    """``out/<vehicle>/<day>/<log_id>`` (the caller adds the format's suffix)."""
    return out / vehicle_id / day / log_id


def write_corpus(
    out: Path,
    cfg: SynthConfig,
    fmt: str = "mcap",
    on_log: Callable[[int, int], None] | None = None,
) -> list[Path]:
    """Generate ``cfg.num_logs`` logs and write them under ``out``; returns the files written.

    ``on_log(done, total)`` is called after each log (progress bars).
    """
    if fmt not in FORMATS:
        raise ValueError(f"unknown format {fmt!r}; choose one of {', '.join(FORMATS)}")
    written: list[Path] = []
    for i in range(cfg.num_logs):
        log = generate_log(cfg, i)
        stem = log_path(Path(out), log.vehicle_id, log.day, log.log_id)
        stem.parent.mkdir(parents=True, exist_ok=True)
        if fmt == "mcap":
            path = stem.with_suffix(".mcap")
            write_mcap(log, path)
            written.append(path)
        else:
            written += write_parquet([log], stem)
        if on_log is not None:
            on_log(i + 1, cfg.num_logs)
    return written
