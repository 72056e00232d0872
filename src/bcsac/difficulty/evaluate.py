"""Binary-classifier metrics in numpy: ROC-AUC, average precision, calibration error, base rate.

Every function takes labels ``y`` (N,) in {0, 1} (bool or int) and scores ``p`` (N,) (any real
scores for the ranking metrics; probabilities in [0, 1] for the calibration ones) and returns NaN
where the metric is undefined (no positives or no negatives; no rows).
"""

from __future__ import annotations

import numpy as np

ECE_BINS = 10
"""Bins of the expected calibration error: equal-width on [0, 1]."""


def _arrays(y: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    y, p = np.asarray(y).astype(np.float64).reshape(-1), np.asarray(p, np.float64).reshape(-1)
    if y.shape != p.shape:
        raise ValueError(f"labels {y.shape} and scores {p.shape} differ in length")
    if not np.isin(y, (0.0, 1.0)).all():
        raise ValueError("labels must be 0 or 1")
    return y, p


def average_ranks(values: np.ndarray) -> np.ndarray:
    """(N,) -> (N,) ranks 1..N in ascending order, tied values sharing their mean rank."""
    order = np.argsort(values, kind="stable")
    sorted_v = values[order]
    first = np.r_[True, sorted_v[1:] != sorted_v[:-1]] if len(values) else np.zeros(0, bool)
    group = np.cumsum(first) - 1
    starts = np.flatnonzero(first)
    ends = np.r_[starts[1:], len(values)]
    mean_rank = (starts + 1 + ends) / 2.0  # mean of ranks start+1 .. end
    ranks = np.empty(len(values))
    ranks[order] = mean_rank[group]
    return ranks


def roc_auc(y: np.ndarray, p: np.ndarray) -> float:
    """Area under the ROC curve: the probability that a random positive scores above a random
    negative, ties counting one half (Mann-Whitney U from average ranks)."""
    y, p = _arrays(y, p)
    n_pos = y.sum()
    n_neg = len(y) - n_pos
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    ranks = average_ranks(p)
    return float((ranks[y == 1].sum() - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg))


def average_precision(y: np.ndarray, p: np.ndarray) -> float:
    """Area under the precision-recall curve as a step sum, AP = sum_k (R_k - R_{k-1}) P_k, over
    the distinct score thresholds in decreasing order (tied scores enter together), as
    scikit-learn's ``average_precision_score``."""
    y, p = _arrays(y, p)
    n_pos = y.sum()
    if n_pos == 0:
        return float("nan")
    order = np.argsort(-p, kind="stable")
    y_s, p_s = y[order], p[order]
    last = np.r_[p_s[1:] != p_s[:-1], True]  # last row of each group of tied scores
    tp = np.cumsum(y_s)[last]
    seen = (np.flatnonzero(last) + 1).astype(np.float64)
    precision, recall = tp / seen, tp / n_pos
    return float(np.sum(np.diff(np.r_[0.0, recall]) * precision))


def expected_calibration_error(y: np.ndarray, p: np.ndarray, bins: int = ECE_BINS) -> float:
    """sum_b (n_b / N) |mean label in b - mean probability in b| over ``bins`` equal-width bins
    of [0, 1] (bin b holds b/bins <= p < (b+1)/bins; p = 1 goes to the last bin)."""
    y, p = _arrays(y, p)
    if len(y) == 0:
        return float("nan")
    if ((p < 0) | (p > 1)).any():
        raise ValueError("calibration needs probabilities in [0, 1]")
    which = np.minimum((p * bins).astype(np.int64), bins - 1)
    gap = np.bincount(which, weights=y - p, minlength=bins)  # n_b (mean y - mean p)
    return float(np.abs(gap).sum() / len(y))


def base_rate(y: np.ndarray) -> float:
    """Share of positives (NaN for no rows)."""
    y = np.asarray(y, np.float64)
    return float(y.mean()) if len(y) else float("nan")


def brier_score(y: np.ndarray, p: np.ndarray) -> float:
    """Mean squared difference between probability and label."""
    y, p = _arrays(y, p)
    return float(np.mean((p - y) ** 2)) if len(y) else float("nan")


def binary_metrics(y: np.ndarray, p: np.ndarray) -> dict[str, float | int | None]:
    """Every metric above, rounded to 6 digits, plus the row and positive counts: plain JSON for
    manifests (an undefined metric is None)."""
    y_arr, _ = _arrays(y, p)

    def r(x: float) -> float | None:
        return round(x, 6) if np.isfinite(x) else None

    return {
        "n": int(len(y_arr)),
        "positives": int(y_arr.sum()),
        "base_rate": r(base_rate(y_arr)),
        "roc_auc": r(roc_auc(y, p)),
        "pr_auc": r(average_precision(y, p)),
        "ece": r(expected_calibration_error(y, p)),
        "brier": r(brier_score(y, p)),
    }


__all__ = [
    "ECE_BINS",
    "average_precision",
    "average_ranks",
    "base_rate",
    "binary_metrics",
    "brier_score",
    "expected_calibration_error",
    "roc_auc",
]
