"""Content checks every log passes before it is segmented, whatever its format."""

from __future__ import annotations

import dataclasses

import numpy as np

from bcsac.ingest.config import IngestConfig
from bcsac.ingest.errors import RejectedInput
from bcsac.ingest.resample import grid_offsets_ns, sorted_by_track_time
from bcsac.schema import RawLog

DROP_KEYS = ("nonfinite", "duplicate")
"""The kinds of other-agent observations :func:`validate_raw_log` drops (and counts)."""


def validate_raw_log(log: RawLog, cfg: IngestConfig) -> tuple[RawLog, dict[str, int]]:
    """``log`` without its bad other-agent observations, and how many of each kind were dropped
    (:data:`DROP_KEYS`); :class:`RejectedInput` with a reason a user can act on when the log
    cannot be used.

    Checks: exactly one ego track; finite ego positions and headings; no ego timestamp twice;
    an ego log at least one segment long. An observation of another track with a NaN or infinite
    position or heading, or at a timestamp its track already has (the first is kept), is a
    missing observation: dropped, not a reason to lose the log.
    """
    tracks = log.tracks
    n_ego = int(np.count_nonzero(tracks.is_ego))
    if n_ego == 0:
        raise RejectedInput("log has no ego track (the logging vehicle)")
    if n_ego > 1:
        raise RejectedInput(f"log has {n_ego} ego tracks; exactly one is allowed")
    ego_obs = tracks.is_ego[tracks.track_index]
    nonfinite = ~(
        np.isfinite(tracks.x_m) & np.isfinite(tracks.y_m) & np.isfinite(tracks.heading_rad)
    )
    _reject_bad_ego(log, nonfinite & ego_obs, "NaN or infinite position/heading")
    duplicate = _repeated(tracks.track_index, tracks.time_ns, ~nonfinite)
    _reject_bad_ego(log, duplicate & ego_obs, "duplicate timestamps")
    drop = nonfinite | duplicate
    counts = {"nonfinite": int(nonfinite.sum()), "duplicate": int(duplicate.sum())}
    if drop.any():
        log = _keep_observations(log, ~drop)
    _check_length(log, cfg)
    return log, counts


def _check_length(log: RawLog, cfg: IngestConfig) -> None:
    tracks = log.tracks
    ego = tracks.is_ego[tracks.track_index]
    ego_time = tracks.time_ns[ego]
    span_ns = int(ego_time.max()) - int(ego_time.min()) if ego_time.size else 0
    span_s = span_ns / 1e9
    if grid_offsets_ns(span_ns, cfg.rate_hz).shape[0] < cfg.num_steps:
        raise RejectedInput(
            f"log is {span_s:.2f} s long; a segment needs {cfg.duration_s:.2f} s of ego states"
            + _unit_hint(ego_time, cfg.duration_s)
        )


_TIME_UNITS = (("microseconds", 1_000), ("milliseconds", 1_000_000), ("seconds", 1_000_000_000))
"""Units a source may have written where bcsac expects nanoseconds, with their factor."""


def _unit_hint(ego_time_ns: np.ndarray, needed_s: float) -> str:
    """A note for a log whose ego samples come faster than any sensor (over 1 kHz) but would be
    1-1000 Hz, and long enough, had its timestamps been in another unit."""
    steps = np.diff(np.sort(ego_time_ns))
    step_ns = float(np.median(steps[steps > 0])) if (steps > 0).any() else 0.0
    span_ns = float(ego_time_ns.max() - ego_time_ns.min()) if ego_time_ns.size else 0.0
    if not 0 < step_ns < 1e6:
        return ""
    for unit, factor in _TIME_UNITS:
        if 1e6 <= step_ns * factor <= 1e9 and span_ns * factor >= needed_s * 1e9:
            return (
                f" (its timestamps look like {unit}, {step_ns:g} apart: bcsac reads nanoseconds "
                f"since the Unix epoch, so multiply them by {factor:,} when writing the log)"
            )
    return ""


def _reject_bad_ego(log: RawLog, bad: np.ndarray, what: str) -> None:
    """RejectedInput naming the first bad ego observation, when there is one."""
    if bad.any():
        first = int(np.flatnonzero(bad)[0])
        raise RejectedInput(
            f"{what} in {int(bad.sum())} observation(s) of the ego track "
            f"{str(log.tracks.track_id[log.tracks.track_index[first]])!r}, "
            f"first at t={int(log.tracks.time_ns[first])} ns"
        )


def _repeated(track: np.ndarray, time_ns: np.ndarray, among: np.ndarray) -> np.ndarray:
    """(N,) bool: observations (of those in ``among``) whose (track, time) an earlier one
    (in input order) already has."""
    out = np.zeros(track.shape[0], bool)
    rows = np.flatnonzero(among)
    if sorted_by_track_time(track[rows], time_ns[rows]):
        return out  # strictly increasing times within every track: nothing repeats
    order = rows[np.lexsort((rows, time_ns[rows], track[rows]))]
    same = (track[order][1:] == track[order][:-1]) & (time_ns[order][1:] == time_ns[order][:-1])
    out[order[1:][same]] = True
    return out


def _keep_observations(log: RawLog, keep: np.ndarray) -> RawLog:
    """``log`` with only the observations ``keep`` (N,) of its tracks."""
    t = log.tracks
    per_obs = {f: getattr(t, f)[keep] for f in t.__dataclass_fields__ if f not in _PER_TRACK}
    return dataclasses.replace(log, tracks=dataclasses.replace(t, **per_obs))


_PER_TRACK = ("track_id", "track_type", "is_ego", "length_m", "width_m", "size_default")
"""The per-track fields of :class:`~bcsac.schema.RawTracks` (the rest are per observation)."""
