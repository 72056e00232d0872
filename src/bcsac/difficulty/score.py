"""Scoring: features -> the model's probability that a segment is hard."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from bcsac.difficulty.model import DifficultyModel, probabilities
from bcsac.errors import DataError


def check_feature_names(model: DifficultyModel, names: Sequence[str]) -> None:
    """ValueError unless ``names`` are the model's feature names, in its order."""
    if tuple(names) != tuple(model.feature_names):
        missing = [n for n in model.feature_names if n not in names]
        extra = [n for n in names if n not in model.feature_names]
        raise DataError(
            "the model was trained on other features than this bcsac computes "
            f"(missing: {missing or 'none'}; new: {extra or 'none'}; or another order); "
            "retrain it with bcsac difficulty train"
        )


def score_segments(model: DifficultyModel, x: np.ndarray) -> np.ndarray:
    """(N, F) features (columns as ``model.feature_names``) -> (N,) float32 probabilities in
    [0, 1]. Deterministic: the same array gives the same bits."""
    x = np.asarray(x, np.float32)
    if x.ndim != 2 or x.shape[1] != len(model.feature_names):
        raise ValueError(
            f"features of shape {x.shape}; the model expects (N, {len(model.feature_names)})"
        )
    if not np.isfinite(x).all():
        raise ValueError("features contain NaN or inf")
    return probabilities(model, x)


__all__ = ["check_feature_names", "score_segments"]
