"""A synthetic corpus written by two worker processes (this module imports no torch, so the
runner's forkserver workers start fast)."""

from __future__ import annotations

from functools import partial
from pathlib import Path

from bcsac.ingest.formats import write_parquet
from bcsac.runner import map_shards
from bcsac.synth import SynthConfig
from bcsac.synth.corpus import log_path
from bcsac.synth.generate import generate_log


def write_log(index: int, cfg: SynthConfig, out: Path) -> None:
    """Generate log ``index`` of ``cfg`` and write it as bcsac Parquet under ``out``."""
    log = generate_log(cfg, index)
    stem = log_path(out, log.vehicle_id, log.day, log.log_id)
    stem.parent.mkdir(parents=True, exist_ok=True)
    write_parquet([log], stem)


def write_corpus_parallel(out: Path, cfg: SynthConfig, workers: int = 2) -> None:
    """Every log of ``cfg`` under ``out``, ``workers`` processes at a time."""
    map_shards(partial(write_log, cfg=cfg, out=out), list(range(cfg.num_logs)), workers=workers)
