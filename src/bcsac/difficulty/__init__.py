"""Difficulty: label segments by re-simulating them with a reference planner (or import labels),
learn P(collision or near-miss) from features of the logged scene, score every segment, and
bucket segments into Top1 / Top10 / Top50 / All by score percentiles of a reference set.

The names below are imported on first use, so ``import bcsac.difficulty.features`` (the feature
workers) does not import torch."""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "FEATURE_NAMES": "features",
    "segment_features": "features",
    "DifficultyConfig": "config",
    "binary_metrics": "evaluate",
    "bucket_summary": "buckets",
    "bucket_table": "buckets",
    "thresholds": "buckets",
    "import_labels": "labels",
    "label_segments": "labels",
    "merge_labels": "labels",
    "load_model": "model",
    "save_model": "model",
    "train_model": "model",
    "score_segments": "score",
    "label": "pipeline",
    "train": "pipeline",
    "bucket": "pipeline",
}
"""Lazy exports. The score stage is ``bcsac.difficulty.pipeline.score`` (``bcsac.difficulty.score``
is the module of ``score_segments``)."""
__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'bcsac.difficulty' has no attribute {name!r}")
    return getattr(importlib.import_module(f"bcsac.difficulty.{_EXPORTS[name]}"), name)
