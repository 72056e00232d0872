"""Stage 1: driving logs -> 10 s / 15 Hz segment datasets."""

from bcsac.ingest.config import IngestConfig
from bcsac.ingest.pipeline import IngestReport, ingest

__all__ = ["IngestConfig", "IngestReport", "ingest"]
