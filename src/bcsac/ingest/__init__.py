"""Stage 1: driving logs -> 10 s / 15 Hz segment datasets.

The entry point is :func:`bcsac.ingest.pipeline.ingest`; its configuration is
:class:`bcsac.ingest.config.IngestConfig`.
"""
