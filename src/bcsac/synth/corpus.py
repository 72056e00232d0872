"""Write a synthetic corpus to disk in one of bcsac's own log formats."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from bcsac.errors import RequestError
from bcsac.ingest.formats import write_mcap, write_parquet
from bcsac.runner import map_shards
from bcsac.synth.config import SynthConfig
from bcsac.synth.generate import generate_log

FORMATS = ("mcap", "parquet")


def log_path(out: Path, vehicle_id: str, day: str, log_id: str) -> Path:
    """``out/<vehicle>/<day>/<log_id>`` (the caller adds the format's suffix)."""
    return out / vehicle_id / day / log_id


def _write_log(job: tuple[Path, SynthConfig, str, int]) -> list[Path]:
    """Generate log ``i`` of the corpus and write it; returns its files."""
    out, cfg, fmt, i = job
    log = generate_log(cfg, i)
    stem = log_path(out, log.vehicle_id, log.day, log.log_id)
    stem.parent.mkdir(parents=True, exist_ok=True)
    if fmt == "mcap":
        path = stem.with_suffix(".mcap")
        write_mcap(log, path)
        return [path]
    return write_parquet([log], stem)


def write_corpus(
    out: Path,
    cfg: SynthConfig,
    fmt: str = "mcap",
    on_log: Callable[[int, int], None] | None = None,
    workers: int = 1,
) -> list[Path]:
    """Generate ``cfg.num_logs`` logs and write them under ``out``; returns the files written.

    Logs are independent (log i depends on the seed and i only), so ``workers`` processes
    generate them in parallel with the same result. ``on_log(done, total)`` is called after each
    log (progress bars).
    """
    if fmt not in FORMATS:
        raise RequestError(f"unknown format {fmt!r}; choose one of {', '.join(FORMATS)}")
    jobs = [(Path(out), cfg, fmt, i) for i in range(cfg.num_logs)]
    done = 0

    def count(_i: int, _files: list[Path]) -> None:
        nonlocal done
        done += 1
        if on_log is not None:
            on_log(done, cfg.num_logs)

    parts = map_shards(_write_log, jobs, workers=workers, on_done=count)
    return [path for files in parts for path in files]
