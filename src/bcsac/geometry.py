"""Geometry shared by several stages: angles, grouped unwrapping, polyline arc length.

All functions are vectorised over whole arrays; shapes are given in each docstring.
"""

from __future__ import annotations

import numpy as np


def wrap_angle(angle_rad: np.ndarray) -> np.ndarray:
    """Wrap angles to [-pi, pi). Any shape."""
    return (np.asarray(angle_rad) + np.pi) % (2.0 * np.pi) - np.pi


def group_starts(group: np.ndarray) -> np.ndarray:
    """(N,) bool: True where a new run of equal ``group`` values starts (``group`` sorted)."""
    starts = np.ones(group.shape[0], dtype=bool)
    starts[1:] = group[1:] != group[:-1]
    return starts


def unwrap_grouped(angle_rad: np.ndarray, group: np.ndarray) -> np.ndarray:
    """Unwrap (N,) angles within each run of equal, sorted ``group`` labels; runs are independent.

    The first angle of each run is kept as given; later ones differ from their predecessor by the
    wrapped step, so the result is continuous within a run.
    """
    angle_rad = np.asarray(angle_rad, dtype=np.float64)
    if angle_rad.size == 0:
        return angle_rad.copy()
    step = np.zeros_like(angle_rad)
    step[1:] = wrap_angle(np.diff(angle_rad))
    starts = group_starts(group)
    step[starts] = 0.0
    total = np.cumsum(step)
    run_id = np.cumsum(starts) - 1
    first_index = np.flatnonzero(starts)
    return angle_rad[first_index][run_id] + total - total[first_index][run_id]


def arc_length(xy: np.ndarray) -> np.ndarray:
    """(..., P, 2) polyline vertices -> (..., P) cumulative arc length from the first vertex, m."""
    seg = np.linalg.norm(np.diff(xy, axis=-2), axis=-1)
    zeros = np.zeros(seg.shape[:-1] + (1,), dtype=seg.dtype)
    return np.concatenate([zeros, np.cumsum(seg, axis=-1)], axis=-1)
