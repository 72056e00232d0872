"""Cut a resampled log into fixed-length segments: windows, agent selection, map, lights, route.

Everything here is a pure function of arrays. One call handles all windows of a log at once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bcsac.ingest.config import IngestConfig
from bcsac.ingest.resample import Resampled

AGENT_FIELDS = ("x_m", "y_m", "heading_rad", "vx_mps", "vy_mps")


@dataclass(frozen=True)
class Windows:
    """``S`` segment windows of ``T`` grid steps; ego-valid throughout."""

    start_step: np.ndarray
    """(S,) int64: first grid step of each window."""
    num_steps: int
    """T, states per window."""

    @property
    def steps(self) -> np.ndarray:
        """(S, T) int64 grid steps of every window."""
        return self.start_step[:, None] + np.arange(self.num_steps)[None, :]


@dataclass(frozen=True)
class SegmentAgents:
    """Dense agent states of ``S`` segments: slot 0 is the ego, slots 1..A the nearest agents."""

    track: np.ndarray
    """(S, A+1) int32: track index in the log of each slot, -1 where empty."""
    values: dict[str, np.ndarray]
    """``AGENT_FIELDS`` name -> (S, A+1, T) float64, 0 where invalid."""
    valid: np.ndarray
    """(S, A+1, T) bool."""


def ego_dense(res: Resampled, ego_track: int) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Ego samples on the full grid -> ({field: (G,)}, valid (G,))."""
    sel = res.track == ego_track
    steps = res.step[sel]
    valid = np.zeros(res.num_steps, dtype=bool)
    valid[steps] = True
    out = {}
    for name in AGENT_FIELDS:
        dense = np.zeros(res.num_steps)
        dense[steps] = getattr(res, name)[sel]
        out[name] = dense
    return out, valid


def cut_windows(ego_valid: np.ndarray, num_steps: int, stride_steps: int) -> Windows:
    """Windows of ``num_steps`` inside each run of ego-valid steps, ``stride_steps`` apart.

    ego_valid: (G,) bool. A gap restarts the window sequence at the next valid step.
    """
    padded = np.concatenate([[False], ego_valid, [False]]).astype(np.int8)
    edges = np.diff(padded)
    run_start = np.flatnonzero(edges == 1)
    run_len = np.flatnonzero(edges == -1) - run_start
    n_win = np.where(run_len >= num_steps, (run_len - num_steps) // stride_steps + 1, 0)
    first = np.repeat(run_start, n_win)
    within = np.arange(first.shape[0]) - np.repeat(np.cumsum(n_win) - n_win, n_win)
    return Windows(start_step=(first + within * stride_steps).astype(np.int64), num_steps=num_steps)


def _expand_to_windows(
    res: Resampled, win: Windows, ego_track: int
) -> tuple[np.ndarray, np.ndarray]:
    """Every non-ego sample once per window that contains it -> (window (E,), sample (E,))."""
    cand = np.flatnonzero(res.track != ego_track)
    k = res.step[cand]
    w_hi = np.searchsorted(win.start_step, k, side="right") - 1
    w_lo = np.searchsorted(win.start_step, k - win.num_steps + 1, side="left")
    count = np.maximum(w_hi - w_lo + 1, 0)
    sample = np.repeat(cand, count)
    within = np.arange(sample.shape[0]) - np.repeat(np.cumsum(count) - count, count)
    return np.repeat(w_lo, count) + within, sample


def select_agents(
    res: Resampled, win: Windows, ego: dict[str, np.ndarray], ego_track: int, cfg: IngestConfig
) -> SegmentAgents:
    """Pick up to ``cfg.max_agents`` agents per window by their closest approach to the ego."""
    n_seg, n_t = win.start_step.shape[0], win.num_steps
    window, sample = _expand_to_windows(res, win, ego_track)
    step = res.step[sample]
    dist = np.hypot(res.x_m[sample] - ego["x_m"][step], res.y_m[sample] - ego["y_m"][step])
    n_tracks = int(res.track.max()) + 1 if res.track.size else 1
    key = window * n_tracks + res.track[sample]
    uniq, inverse = np.unique(key, return_inverse=True)
    closest = np.full(uniq.shape[0], np.inf)
    np.minimum.at(closest, inverse, dist)
    u_win, u_track = uniq // n_tracks, uniq % n_tracks
    order = np.lexsort((u_track, closest, u_win))
    rank = np.empty(uniq.shape[0], dtype=np.int64)
    first_of_window = np.searchsorted(u_win[order], u_win[order], side="left")
    rank[order] = np.arange(order.shape[0]) - first_of_window
    keep_pair = (rank < cfg.max_agents) & (closest <= cfg.agent_radius_m)
    slot_of_pair = np.where(keep_pair, rank + 1, -1)
    track = np.full((n_seg, cfg.max_agents + 1), -1, dtype=np.int32)
    track[:, 0] = ego_track
    track[u_win[keep_pair], slot_of_pair[keep_pair]] = u_track[keep_pair]
    slot = slot_of_pair[inverse]
    use = slot >= 0
    at = (window[use], slot[use], step[use] - win.start_step[window[use]])
    values = {}
    steps = win.steps
    for name in AGENT_FIELDS:
        dense = np.zeros((n_seg, cfg.max_agents + 1, n_t))
        dense[at] = getattr(res, name)[sample[use]]
        dense[:, 0, :] = ego[name][steps]
        values[name] = dense
    valid = np.zeros((n_seg, cfg.max_agents + 1, n_t), dtype=bool)
    valid[at] = True
    valid[:, 0, :] = True
    return SegmentAgents(track=track, values=values, valid=valid)
