"""Content checks every log passes before it is segmented, whatever its format."""

from __future__ import annotations

import numpy as np

from bcsac.ingest.config import IngestConfig
from bcsac.ingest.errors import RejectedInput
from bcsac.ingest.resample import grid_offsets_ns, sorted_by_track_time
from bcsac.schema import RawLog


def validate_raw_log(log: RawLog, cfg: IngestConfig) -> None:
    """Raise :class:`RejectedInput` with a reason a user can act on, or return quietly.

    Checks: exactly one ego track; finite positions and headings; no track observed twice at one
    timestamp; an ego log at least one segment long.
    """
    tracks = log.tracks
    n_ego = int(np.count_nonzero(tracks.is_ego))
    if n_ego == 0:
        raise RejectedInput("log has no ego track (the logging vehicle)")
    if n_ego > 1:
        raise RejectedInput(f"log has {n_ego} ego tracks; exactly one is allowed")
    _check_finite(log)
    _check_duplicates(log)
    ego = tracks.is_ego[tracks.track_index]
    ego_time = tracks.time_ns[ego]
    span_ns = int(ego_time.max()) - int(ego_time.min()) if ego_time.size else 0
    span_s = span_ns / 1e9
    if grid_offsets_ns(span_ns, cfg.rate_hz).shape[0] < cfg.num_steps:
        raise RejectedInput(
            f"log is {span_s:.2f} s long; a segment needs {cfg.duration_s:.2f} s of ego states"
        )


def _check_finite(log: RawLog) -> None:
    t = log.tracks
    bad = ~(np.isfinite(t.x_m) & np.isfinite(t.y_m) & np.isfinite(t.heading_rad))
    if bad.any():
        first = int(np.flatnonzero(bad)[0])
        track = t.track_id[t.track_index[first]]
        raise RejectedInput(
            f"NaN or infinite position/heading in {int(bad.sum())} observation(s), "
            f"first in track {track!r} at t={int(t.time_ns[first])} ns"
        )


def _check_duplicates(log: RawLog) -> None:
    t = log.tracks
    if sorted_by_track_time(t.track_index, t.time_ns):
        return  # strictly increasing times within every track: no duplicates
    order = np.lexsort((t.time_ns, t.track_index))
    track = t.track_index[order]
    time = t.time_ns[order]
    dup = (track[1:] == track[:-1]) & (time[1:] == time[:-1])
    if dup.any():
        first = int(np.flatnonzero(dup)[0])
        raise RejectedInput(
            f"duplicate timestamps: {int(dup.sum())} observation(s) repeat a (track, time), "
            f"first track {t.track_id[track[first]]!r} at t={int(time[first])} ns"
        )
