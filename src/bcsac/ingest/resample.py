"""Resample every track of a log onto one regular time grid, vectorised over all tracks at once.

The grid starts at the ego's first timestamp. Each track is sampled at the grid steps inside its own
observed span. Positions are interpolated with a cubic Hermite spline whose tangents are finite
differences of the positions (Catmull-Rom on uneven times), so curved motion keeps millimetre
accuracy between 10 Hz samples; unwrapped headings and velocities are interpolated linearly. A step
is dropped when its bracketing source samples are more than ``max_gap_s`` apart.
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
    """(G,) int64 offsets ``round(k * 1e9 / rate_hz)`` of all grid steps that are <= ``span_ns``."""
    dt_ns = 1e9 / rate_hz
    count = int(span_ns // dt_ns) + 2
    grid = np.round(np.arange(count) * dt_ns).astype(np.int64)
    return grid[grid <= span_ns]


def finite_difference_tangent(
    track: np.ndarray, time_s: np.ndarray, pos: np.ndarray, max_gap_s: float = np.inf
) -> np.ndarray:
    """(N,) d pos / dt of sorted (track, time) observations.

    Central differences where both neighbours are in the same track and within ``max_gap_s``,
    one-sided where only one is, 0 for an isolated observation.
    """
    n = pos.shape[0]
    step = np.full(max(n - 1, 0), np.nan)
    if n > 1:
        dt = time_s[1:] - time_s[:-1]
        ok = (track[1:] == track[:-1]) & (dt > 0) & (dt <= max_gap_s)
        step = np.where(ok, (pos[1:] - pos[:-1]) / np.where(dt > 0, dt, 1.0), np.nan)
    back = np.concatenate([[np.nan], step])
    fwd = np.concatenate([step, [np.nan]])
    central = np.full(n, np.nan)
    if n > 2:
        span = time_s[2:] - time_s[:-2]
        both = np.isfinite(back[1:-1]) & np.isfinite(fwd[1:-1])
        central[1:-1] = np.where(both, (pos[2:] - pos[:-2]) / np.where(span > 0, span, 1.0), np.nan)
    out = np.where(np.isfinite(central), central, np.where(np.isfinite(fwd), fwd, back))
    return np.nan_to_num(out)


def hermite(
    p0: np.ndarray, p1: np.ndarray, m0: np.ndarray, m1: np.ndarray, h: np.ndarray, w: np.ndarray
) -> np.ndarray:
    """Cubic Hermite between p0 and p1 (tangents m0, m1, interval h s) at fraction w in [0, 1].

    ``p0, p1, m0, m1``: (..., M); ``h, w``: (M,). Written as p0 plus polynomial weights of
    (p1 - p0), m0 and m1, to keep temporaries few.
    """
    w2 = w * w
    a = w2 * (3.0 - 2.0 * w)  # weight of p1 - p0
    b = (w2 * w - 2.0 * w2 + w) * h  # weight of m0
    c = (w2 * w - w2) * h  # weight of m1
    out = p1 - p0
    out *= a
    out += p0
    out += b * m0
    out += c * m1
    return out


def interpolate_track(time_s: np.ndarray, pos: np.ndarray, query_s: np.ndarray) -> np.ndarray:
    """The same spline as :func:`resample_tracks` for one track: (N,) samples -> (Q,) values."""
    m = finite_difference_tangent(np.zeros(time_s.shape[0], np.int32), time_s, pos)
    i0 = np.clip(np.searchsorted(time_s, query_s, side="right") - 1, 0, time_s.shape[0] - 2)
    h = time_s[i0 + 1] - time_s[i0]
    w = (query_s - time_s[i0]) / h
    return hermite(pos[i0], pos[i0 + 1], m[i0], m[i0 + 1], h, w)


def _queries(
    track_sorted: np.ndarray, time_rel: np.ndarray, grid: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Grid steps inside each track's observed span -> (query group, query step), ragged."""
    starts = group_starts(track_sorted)
    first = np.flatnonzero(starts)
    last = np.append(first[1:] - 1, track_sorted.shape[0] - 1)
    k_lo = np.searchsorted(grid, time_rel[first], side="left")
    k_hi = np.searchsorted(grid, time_rel[last], side="right") - 1
    counts = np.maximum(k_hi - k_lo + 1, 0)
    q_group = np.repeat(np.arange(first.shape[0]), counts)
    q_step = np.arange(q_group.shape[0]) + np.repeat(k_lo - (np.cumsum(counts) - counts), counts)
    return q_group, q_step


def sorted_by_track_time(track: np.ndarray, time_ns: np.ndarray) -> bool:
    """True when (N,) observations are already ordered by (track, time) (the readers' order)."""
    if track.shape[0] < 2:
        return True
    dt, dk = np.diff(time_ns), np.diff(track)
    return bool(((dk > 0) | ((dk == 0) & (dt > 0))).all())


def _bracket(
    trk: np.ndarray, time_rel: np.ndarray, grid: np.ndarray, max_gap_s: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Bracketing source samples of every fillable grid query.

    Returns (i0, i1, w, h_s, step): left/right observation, fraction in [0, 1], interval in s, and
    grid step, for the M queries that lie inside a track's span and not across a long gap.
    """
    group = np.cumsum(group_starts(trk)) - 1
    q_group, q_step = _queries(trk, time_rel, grid)
    t_min = int(time_rel.min())
    span = int(time_rel.max()) - t_min + 1
    key_obs = group * span + (time_rel - t_min)
    q_time = grid[q_step]
    i0 = np.searchsorted(key_obs, q_group * span + (q_time - t_min), side="right") - 1
    i1 = np.minimum(i0 + 1, trk.shape[0] - 1)
    exact = time_rel[i0] == q_time
    gap = (time_rel[i1] - time_rel[i0]).astype(np.float64)
    ok = exact | ((group[i1] == group[i0]) & (gap <= max_gap_s * 1e9) & (gap > 0))
    i0, i1, exact, gap, q_time, q_step = i0[ok], i1[ok], exact[ok], gap[ok], q_time[ok], q_step[ok]
    i1 = np.where(exact, i0, i1)
    w = np.where(exact, 0.0, (q_time - time_rel[i0]) / np.where(exact, 1.0, gap))
    return i0, i1, w, np.where(exact, 0.0, gap / 1e9), q_step


def resample_tracks(tracks: RawTracks, rate_hz: float, max_gap_s: float) -> Resampled:
    """Resample all tracks onto the ego-anchored grid. Requires exactly one ego track."""
    if sorted_by_track_time(tracks.track_index, tracks.time_ns):
        order = np.arange(tracks.n_obs)
    else:
        order = np.lexsort((tracks.time_ns, tracks.track_index))
    trk = tracks.track_index[order]
    time_ns = tracks.time_ns[order]
    ego_time = time_ns[tracks.is_ego[trk]]
    t_ref = int(ego_time.min())
    time_rel = time_ns - t_ref
    grid = grid_offsets_ns(int(ego_time.max()) - t_ref, rate_hz)
    i0, i1, w, h_s, step = _bracket(trk, time_rel, grid, max_gap_s)
    time_s = time_rel / 1e9
    pos = np.stack([tracks.x_m[order], tracks.y_m[order]])
    tangent = np.stack([finite_difference_tangent(trk, time_s, p, max_gap_s) for p in pos])
    vel = np.stack([tracks.vx_mps[order], tracks.vy_mps[order]])
    vel = np.where(np.isfinite(vel), vel, tangent)
    lin = np.concatenate([unwrap_grouped(tracks.heading_rad[order], trk)[None], vel])
    lin0 = lin[:, i0]
    lin = lin[:, i1] - lin0
    lin *= w
    lin += lin0
    xy = hermite(pos[:, i0], pos[:, i1], tangent[:, i0], tangent[:, i1], h_s, w)
    return Resampled(
        t_ref_ns=t_ref,
        grid_offset_ns=grid,
        track=trk[i0].astype(np.int32),
        step=step.astype(np.int64),
        x_m=xy[0],
        y_m=xy[1],
        heading_rad=wrap_angle(lin[0]),
        vx_mps=lin[1],
        vy_mps=lin[2],
    )
