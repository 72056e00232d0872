"""Resample every track of a log onto one regular time grid, vectorised over all tracks at once.

The grid starts at the ego's first timestamp. Each track is sampled at the grid steps inside its own
observed span; positions, unwrapped headings and velocities are interpolated linearly in time, and a
step is dropped when its bracketing source samples are more than ``max_gap_s`` apart.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bcsac.geometry import group_starts, unwrap_grouped, wrap_angle
from bcsac.schema import RawTracks


@dataclass(frozen=True)
class Resampled:
    """Valid grid samples of all tracks of one log, ragged: ``M`` (track, step) samples.

    Samples are sorted by (track, step). Grid step ``k`` is at ``t_ref_ns + grid_offset_ns[k]``.
    """

    t_ref_ns: int
    """Time of grid step 0 (the ego's first timestamp), ns."""
    grid_offset_ns: np.ndarray
    """(G,) int64: offset of each grid step from ``t_ref_ns``."""
    track: np.ndarray
    """(M,) int32: track index of each sample."""
    step: np.ndarray
    """(M,) int64: grid step of each sample."""
    x_m: np.ndarray
    """(M,) float64."""
    y_m: np.ndarray
    """(M,) float64."""
    heading_rad: np.ndarray
    """(M,) float64, wrapped to [-pi, pi)."""
    vx_mps: np.ndarray
    """(M,) float64."""
    vy_mps: np.ndarray
    """(M,) float64."""

    @property
    def num_steps(self) -> int:
        return int(self.grid_offset_ns.shape[0])


def grid_offsets_ns(span_ns: int, rate_hz: float) -> np.ndarray:
    """(G,) int64 offsets ``round(k * 1e9 / rate_hz)`` of all grid steps within ``span_ns``."""
    dt_ns = 1e9 / rate_hz
    count = int(np.floor(span_ns / dt_ns + 1e-6)) + 1
    return np.round(np.arange(count) * dt_ns).astype(np.int64)


def _finite_difference_velocity(
    track: np.ndarray, time_s: np.ndarray, pos: np.ndarray
) -> np.ndarray:
    """(N,) velocity of sorted (track, time) observations by forward/backward differences."""
    n = pos.shape[0]
    fwd = np.full(n, np.nan)
    if n > 1:
        same = track[1:] == track[:-1]
        step = np.where(same, (pos[1:] - pos[:-1]) / np.maximum(time_s[1:] - time_s[:-1], 1e-9), np.nan)
        fwd[:-1] = step
        back = np.full(n, np.nan)
        back[1:] = step
        fwd = np.where(np.isnan(fwd), back, fwd)
    return np.nan_to_num(fwd)


def _queries(
    track_sorted: np.ndarray, time_rel: np.ndarray, grid: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Grid steps inside each track's observed span -> (query track, query step), ragged."""
    starts = group_starts(track_sorted)
    first = np.flatnonzero(starts)
    last = np.append(first[1:] - 1, track_sorted.shape[0] - 1)
    k_lo = np.searchsorted(grid, time_rel[first], side="left")
    k_hi = np.searchsorted(grid, time_rel[last], side="right") - 1
    counts = np.maximum(k_hi - k_lo + 1, 0)
    q_group = np.repeat(np.arange(first.shape[0]), counts)
    within = np.arange(q_group.shape[0]) - np.repeat(np.cumsum(counts) - counts, counts)
    return q_group, np.repeat(k_lo, counts) + within


def resample_tracks(tracks: RawTracks, rate_hz: float, max_gap_s: float) -> Resampled:
    """Resample all tracks onto the ego-anchored grid. Requires exactly one ego track."""
    order = np.lexsort((tracks.time_ns, tracks.track_index))
    trk = tracks.track_index[order]
    ego_obs = tracks.is_ego[trk]
    t_ref = int(tracks.time_ns[order][ego_obs].min())
    t_end = int(tracks.time_ns[order][ego_obs].max())
    time_rel = tracks.time_ns[order] - t_ref
    grid = grid_offsets_ns(t_end - t_ref, rate_hz)
    group = np.cumsum(group_starts(trk)) - 1
    q_group, q_step = _queries(trk, time_rel, grid)
    span = int(time_rel.max() - time_rel.min()) + 1
    key_obs = group * span + (time_rel - time_rel.min())
    q_time = grid[q_step]
    i0 = np.searchsorted(key_obs, q_group * span + (q_time - time_rel.min()), side="right") - 1
    i1 = np.minimum(i0 + 1, trk.shape[0] - 1)
    exact = time_rel[i0] == q_time
    gap = (time_rel[i1] - time_rel[i0]).astype(np.float64)
    ok = exact | ((group[i1] == group[i0]) & (gap <= max_gap_s * 1e9) & (gap > 0))
    w = np.where(exact, 0.0, (q_time - time_rel[i0]) / np.where(gap > 0, gap, 1.0))
    time_s = time_rel / 1e9
    x = tracks.x_m[order]
    y = tracks.y_m[order]
    vx = tracks.vx_mps[order]
    vy = tracks.vy_mps[order]
    vx = np.where(np.isfinite(vx), vx, _finite_difference_velocity(trk, time_s, x))
    vy = np.where(np.isfinite(vy), vy, _finite_difference_velocity(trk, time_s, y))
    head = unwrap_grouped(tracks.heading_rad[order], trk)

    def lerp(v: np.ndarray) -> np.ndarray:
        return (v[i0] + w * (v[i1] - v[i0]))[ok]

    return Resampled(
        t_ref_ns=t_ref,
        grid_offset_ns=grid,
        track=trk[i0][ok].astype(np.int32),
        step=q_step[ok].astype(np.int64),
        x_m=lerp(x),
        y_m=lerp(y),
        heading_rad=wrap_angle(lerp(head)),
        vx_mps=lerp(vx),
        vy_mps=lerp(vy),
    )
