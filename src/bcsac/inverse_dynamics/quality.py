"""The quality summary of ``bcsac infer-actions``: mergeable across shards in bounded memory.

Each shard turns its fit into a JSON-ready *partial* (:func:`shard_quality`); partials add up
(:func:`merge`) in any order and :func:`summarise` turns the total into the manifest's
``quality.actions`` block. Memory and marker size are bounded by the histogram, not the data.

Definitions (per group: ``ego`` = the logging vehicle, ``others`` = the non-ego vehicles):

* ``tracks``: fitted tracks; ``skipped``: selected tracks with fewer than ``min_valid_steps``
  valid steps, not fitted.
* ``actions``: valid actions (the log holds both ends of the step).
* ``corner_rmse_p50_m`` / ``p95``: quantiles of ``corner_residual_m`` over valid actions.
* ``replay_drift_p50_m`` / ``p95`` / ``max``: quantiles of ``replay_error_m`` over valid states;
  the max is exact.
* ``at_bound_share``: share of valid actions whose steer or accel sits on a bound.
* ``infeasible``: fitted tracks flagged infeasible.

A quantile ``q`` is the smallest value ``v`` with at least a share ``q`` of the values ``<= v``
(numpy's ``method="inverted_cdf"``), read from a histogram of :data:`BINS_PER_DECADE` log-spaced
bins per decade over ``[HIST_MIN_M, HIST_MAX_M)``: the bin's geometric centre, clipped to the
exact min and max, so it is within 0.6 % of the true value. Values below ``HIST_MIN_M`` (zeros
included) share one bin, read as the exact min (absolute error below ``HIST_MIN_M``); values of
``HIST_MAX_M`` or more share one bin, read as the exact max.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

HIST_MIN_M = 1e-6
HIST_MAX_M = 1e3
BINS_PER_DECADE = 200
N_BINS = round(math.log10(HIST_MAX_M / HIST_MIN_M) * BINS_PER_DECADE) + 2
"""Log-spaced bins plus one underflow (``< HIST_MIN_M``, zeros included) and one overflow bin."""
MAX_LISTED_SEGMENTS = 100
"""``infeasible_ego_segments`` lists at most this many ids (the first, sorted)."""
GROUPS = ("ego", "others")


def _bins(values_m: np.ndarray) -> np.ndarray:
    """(N,) non-negative values -> (N,) int bin index in ``[0, N_BINS)``."""
    v = np.maximum(np.asarray(values_m, dtype=np.float64), HIST_MIN_M * 0.5)
    idx = np.floor(np.log10(v / HIST_MIN_M) * BINS_PER_DECADE).astype(np.int64) + 1
    return np.clip(idx, 0, N_BINS - 1)


def histogram(values_m: np.ndarray) -> dict[str, Any]:
    """(N,) values -> JSON-ready histogram: count, exact min/max, sparse ``[bin, count]`` pairs."""
    v = np.asarray(values_m, dtype=np.float64).reshape(-1)
    counts = np.bincount(_bins(v), minlength=N_BINS)
    nz = np.flatnonzero(counts)
    return {
        "n": int(v.size),
        "min": float(v.min()) if v.size else None,
        "max": float(v.max()) if v.size else None,
        "bins": np.stack([nz, counts[nz]], axis=1).tolist(),
    }


def _dense(hist: dict[str, Any]) -> np.ndarray:
    counts = np.zeros(N_BINS, dtype=np.int64)
    if hist["bins"]:
        pairs = np.asarray(hist["bins"], dtype=np.int64)
        np.add.at(counts, pairs[:, 0], pairs[:, 1])
    return counts


def merge_histograms(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    """The histogram of the union of two histograms' values."""
    counts = _dense(a) + _dense(b)
    nz = np.flatnonzero(counts)
    mins = [x for x in (a["min"], b["min"]) if x is not None]
    maxs = [x for x in (a["max"], b["max"]) if x is not None]
    return {
        "n": a["n"] + b["n"],
        "min": min(mins) if mins else None,
        "max": max(maxs) if maxs else None,
        "bins": np.stack([nz, counts[nz]], axis=1).tolist(),
    }


def quantile(hist: dict[str, Any], q: float) -> float | None:
    """The ``q`` quantile (see the module docstring) of a histogram; None when it is empty."""
    if hist["n"] == 0:
        return None
    rank = max(math.ceil(q * hist["n"]), 1)
    b = int(np.searchsorted(np.cumsum(_dense(hist)), rank))
    if b == N_BINS - 1:  # overflow: values of HIST_MAX_M or more
        return float(hist["max"])
    centre = HIST_MIN_M * 10.0 ** ((b - 0.5) / BINS_PER_DECADE) if b > 0 else 0.0
    return float(min(max(centre, hist["min"]), hist["max"]))


def _group_partial(a: dict[str, np.ndarray], rows: np.ndarray, skipped: int) -> dict[str, Any]:
    """Counts and histograms of the fitted tracks ``rows`` (B,) bool (``a``: see shard_quality)."""
    valid = a["valid"][rows]
    return {
        "tracks": int(rows.sum()),
        "skipped": int(skipped),
        "actions": int(valid.sum()),
        "at_bound": int((a["at_bound"][rows] & valid).sum()),
        "infeasible": int(a["infeasible"][rows].sum()),
        "corner": histogram(a["corner_residual_m"][rows][valid]),
        "drift": histogram(a["replay_error_m"][rows][a["state_valid"][rows]]),
    }


def shard_quality(
    arrays: dict[str, np.ndarray], skipped: dict[str, int], groups: tuple[str, ...]
) -> dict[str, Any]:
    """The partial summary of one shard's B fitted tracks.

    ``arrays`` holds, as written to the table: ``is_ego`` (B,) bool, ``segment_id`` (B,) str,
    ``infeasible`` (B,) bool, ``valid`` (B, T) bool (valid actions), ``at_bound`` (B, T) bool
    (steer or accel on a bound), ``corner_residual_m`` (B, T), ``replay_error_m`` (B, T+1), and
    ``state_valid`` (B, T+1) bool (valid logged states). ``skipped`` maps each group to its tracks
    left unfitted; ``groups`` are the groups this run fits.
    """
    is_ego = arrays["is_ego"]
    parts = {"ego": is_ego, "others": ~is_ego}
    bad = is_ego & arrays["infeasible"]
    bad_ego = np.sort(np.asarray(arrays["segment_id"], dtype=str)[bad])
    return {
        "groups": {g: _group_partial(arrays, parts[g], skipped.get(g, 0)) for g in groups},
        "infeasible_ego_count": int(bad_ego.size),
        "infeasible_ego_segments": bad_ego[:MAX_LISTED_SEGMENTS].tolist(),
    }


def empty_quality(groups: tuple[str, ...]) -> dict[str, Any]:
    """The partial of no tracks (a rejected shard, or the start of a merge)."""
    empty: dict[str, Any] = {"n": 0, "min": None, "max": None, "bins": []}
    zero = {"tracks": 0, "skipped": 0, "actions": 0, "at_bound": 0, "infeasible": 0}
    return {
        "groups": {g: {**zero, "corner": empty, "drift": empty} for g in groups},
        "infeasible_ego_count": 0,
        "infeasible_ego_segments": [],
    }


def merge(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    """Two partials -> the partial of both (commutative and associative)."""
    groups = {}
    for g, ga in a["groups"].items():
        gb = b["groups"][g]
        counts = {k: ga[k] + gb[k] for k in ("tracks", "skipped", "actions", "at_bound")}
        groups[g] = {
            **counts,
            "infeasible": ga["infeasible"] + gb["infeasible"],
            "corner": merge_histograms(ga["corner"], gb["corner"]),
            "drift": merge_histograms(ga["drift"], gb["drift"]),
        }
    ids = sorted(a["infeasible_ego_segments"] + b["infeasible_ego_segments"])
    return {
        "groups": groups,
        "infeasible_ego_count": a["infeasible_ego_count"] + b["infeasible_ego_count"],
        "infeasible_ego_segments": ids[:MAX_LISTED_SEGMENTS],
    }


def _sig(x: float | None, digits: int = 6) -> float | None:
    return None if x is None else float(f"{x:.{digits}g}")


def _group_summary(g: dict[str, Any]) -> dict[str, Any]:
    return {
        "tracks": g["tracks"],
        "actions": g["actions"],
        "skipped": g["skipped"],
        "corner_rmse_p50_m": _sig(quantile(g["corner"], 0.50)),
        "corner_rmse_p95_m": _sig(quantile(g["corner"], 0.95)),
        "replay_drift_p50_m": _sig(quantile(g["drift"], 0.50)),
        "replay_drift_p95_m": _sig(quantile(g["drift"], 0.95)),
        "replay_drift_max_m": g["drift"]["max"],
        "at_bound_share": _sig(g["at_bound"] / g["actions"]) if g["actions"] else None,
        "infeasible": g["infeasible"],
    }


def summarise(
    total: dict[str, Any], *, mode: str, agents: str, shards: int, rejects: list[dict[str, str]]
) -> dict[str, Any]:
    """The manifest's ``quality.actions`` block from the merged partial of every shard."""
    groups = {g: _group_summary(v) for g, v in total["groups"].items()}
    return {
        "mode": mode,
        "agents": agents,
        "shards": shards,
        "tracks": sum(g["tracks"] for g in groups.values()),
        "skipped_tracks": sum(g["skipped"] for g in groups.values()),
        "groups": groups,
        "infeasible_ego_count": total["infeasible_ego_count"],
        "infeasible_ego_segments": total["infeasible_ego_segments"],
        "rejects": sorted(rejects, key=lambda r: r["path"]),
    }
