"""Format-independent assembly of :class:`~bcsac.schema.RawLog` parts from flat arrays.

Every reader decodes its files into flat per-observation numpy arrays and hands them to the
builders here, so all formats agree on one *canonical* layout:

* tracks: the ego first, then the other tracks sorted by ``track_id``; observations sorted by
  ``(time_ns, track_index)``; a track's type is that of its earliest observation; its box size is
  the median of its rows that have one, else :data:`~bcsac.schema.DEFAULT_BOX_SIZE_M` for its type
  (``size_default=True``);
* lights: signal heads sorted by ``light_id`` (position and lane from the head's earliest
  observation); observations sorted by ``(time_ns, light_index)``;
* map: features in source order, CSR offsets built from per-feature counts.

Everything is vectorised: the only Python loops run over enum members or unique names.
"""

from __future__ import annotations

import datetime as dt
import enum

import numpy as np

from bcsac.ingest.errors import RejectedInput
from bcsac.schema import (
    DEFAULT_BOX_SIZE_M,
    AgentType,
    RawLights,
    RawLog,
    RawMap,
    RawTracks,
    enum_names,
)

_DEFAULT_LENGTH_M = np.array([DEFAULT_BOX_SIZE_M[t][0] for t in AgentType], np.float32)
_DEFAULT_WIDTH_M = np.array([DEFAULT_BOX_SIZE_M[t][1] for t in AgentType], np.float32)


def codes_from_names(names: np.ndarray, kind: type[enum.IntEnum], what: str) -> np.ndarray:
    """Lower-case enum names -> int8 codes; an unknown name rejects the input."""
    unique_names, inverse = np.unique(np.asarray(names, dtype=np.str_), return_inverse=True)
    lookup = {name: code for code, name in enumerate(enum_names(kind)) if name}
    unknown = sorted(set(unique_names.tolist()) - lookup.keys())
    if unknown:
        known = ", ".join(sorted(lookup))
        raise RejectedInput(
            f"unknown {what} {', '.join(map(repr, unknown))}; expected one of {known}"
        )
    table = np.array([lookup[n] for n in unique_names.tolist()], np.int8)
    return table[inverse.reshape(-1)] if table.size else np.zeros(0, np.int8)


def names_from_codes(codes: np.ndarray, kind: type[enum.IntEnum]) -> np.ndarray:
    """int codes -> lower-case enum names (a str array)."""
    return np.asarray(enum_names(kind), dtype=np.str_)[np.asarray(codes, np.int64)]


def group_median(group: np.ndarray, values: np.ndarray, n_groups: int) -> np.ndarray:
    """Per-group median of ``values`` ignoring NaN; NaN for a group without a value."""
    values = np.asarray(values, np.float64)
    order = np.lexsort((values, group))  # NaN sorts last within each group
    sorted_values = values[order]
    n_valid = np.bincount(group[~np.isnan(values)], minlength=n_groups)
    start = np.concatenate([[0], np.cumsum(np.bincount(group, minlength=n_groups))[:-1]])
    low = start + np.maximum(n_valid - 1, 0) // 2
    high = start + n_valid // 2
    safe = np.minimum(np.stack([low, high]), max(sorted_values.size - 1, 0))
    picked = sorted_values[safe] if sorted_values.size else np.zeros((2, n_groups))
    median = 0.5 * (picked[0] + picked[1])
    return np.where(n_valid > 0, median, np.nan)


def build_tracks(
    *,
    is_ego: np.ndarray,
    track_id: np.ndarray,
    type_code: np.ndarray,
    time_ns: np.ndarray,
    xy_heading: tuple[np.ndarray, np.ndarray, np.ndarray],
    v_mps: tuple[np.ndarray, np.ndarray],
    size_m: tuple[np.ndarray, np.ndarray],
) -> RawTracks:
    """Canonical :class:`RawTracks` from per-observation arrays (NaN size = none in the source)."""
    is_ego = np.asarray(is_ego, bool)
    track_id = np.asarray(track_id, dtype=np.str_)
    time_ns = np.asarray(time_ns, np.int64)
    key = np.char.add(np.where(is_ego, "0", "1"), track_id)  # ego first, then by id
    _, first, inverse = np.unique(key, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1).astype(np.int32)
    order = np.lexsort((inverse, time_ns))
    track_index = inverse[order]
    n_tracks = int(first.size)
    earliest = order[np.unique(track_index, return_index=True)[1]]
    track_type = np.asarray(type_code, np.int8)[earliest]
    length = group_median(inverse, size_m[0], n_tracks)
    width = group_median(inverse, size_m[1], n_tracks)
    size_default = np.isnan(length) | np.isnan(width)
    return RawTracks(
        track_id=track_id[first],
        track_type=track_type,
        is_ego=is_ego[first],
        length_m=np.where(size_default, _DEFAULT_LENGTH_M[track_type], length).astype(np.float32),
        width_m=np.where(size_default, _DEFAULT_WIDTH_M[track_type], width).astype(np.float32),
        size_default=size_default,
        track_index=track_index,
        time_ns=time_ns[order],
        x_m=np.asarray(xy_heading[0], np.float64)[order],
        y_m=np.asarray(xy_heading[1], np.float64)[order],
        heading_rad=np.asarray(xy_heading[2], np.float64)[order],
        vx_mps=np.asarray(v_mps[0], np.float64)[order],
        vy_mps=np.asarray(v_mps[1], np.float64)[order],
    )


def csr_offsets(counts: np.ndarray) -> np.ndarray:
    """(F,) counts -> (F+1,) int64 CSR offsets."""
    return np.concatenate([[0], np.cumsum(np.asarray(counts, np.int64))]).astype(np.int64)


def build_map(
    *,
    feature_id: np.ndarray,
    feature_type: np.ndarray,
    point_counts: np.ndarray,
    x_m: np.ndarray,
    y_m: np.ndarray,
    successor_counts: np.ndarray,
    successor_ids: np.ndarray,
) -> RawMap:
    """:class:`RawMap` from per-feature counts and flat vertex / successor arrays."""
    return RawMap(
        feature_id=np.asarray(feature_id, np.int64),
        feature_type=np.asarray(feature_type, np.int8),
        offsets=csr_offsets(point_counts),
        points_xy=np.stack([np.asarray(x_m, np.float64), np.asarray(y_m, np.float64)], axis=1),
        successor_offsets=csr_offsets(successor_counts),
        successor_ids=np.asarray(successor_ids, np.int64),
    )


def build_lights(
    *,
    light_id: np.ndarray,
    x_m: np.ndarray,
    y_m: np.ndarray,
    lane_id: np.ndarray,
    time_ns: np.ndarray,
    state: np.ndarray,
) -> RawLights:
    """Canonical :class:`RawLights` from per-observation arrays."""
    light_id = np.asarray(light_id, np.int64)
    time_ns = np.asarray(time_ns, np.int64)
    heads, inverse = np.unique(light_id, return_inverse=True)
    inverse = inverse.reshape(-1).astype(np.int32)
    order = np.lexsort((inverse, time_ns))
    earliest = order[np.unique(inverse[order], return_index=True)[1]]
    xy = np.stack([np.asarray(x_m, np.float64), np.asarray(y_m, np.float64)], axis=1)
    return RawLights(
        light_id=heads,
        light_xy=xy[earliest].reshape(-1, 2),
        lane_id=np.asarray(lane_id, np.int64)[earliest],
        light_index=inverse[order],
        time_ns=time_ns[order],
        state=np.asarray(state, np.int8)[order],
    )


def observation_rows(tracks: RawTracks) -> dict[str, np.ndarray]:
    """Per-observation view of ``tracks`` (track metadata repeated; NaN size where defaulted)."""
    ti = tracks.track_index
    no_size = tracks.size_default[ti]
    return {
        "is_ego": tracks.is_ego[ti],
        "track_id": tracks.track_id[ti],
        "type_code": tracks.track_type[ti],
        "time_ns": tracks.time_ns,
        "x": tracks.x_m,
        "y": tracks.y_m,
        "heading": tracks.heading_rad,
        "vx": tracks.vx_mps,
        "vy": tracks.vy_mps,
        "length": np.where(no_size, np.nan, tracks.length_m[ti].astype(np.float64)),
        "width": np.where(no_size, np.nan, tracks.width_m[ti].astype(np.float64)),
    }


def canonical_tracks(tracks: RawTracks) -> RawTracks:
    """``tracks`` in the canonical order every reader returns (see the module docstring)."""
    rows = observation_rows(tracks)
    return build_tracks(
        is_ego=rows["is_ego"],
        track_id=rows["track_id"],
        type_code=rows["type_code"],
        time_ns=rows["time_ns"],
        xy_heading=(rows["x"], rows["y"], rows["heading"]),
        v_mps=(rows["vx"], rows["vy"]),
        size_m=(rows["length"], rows["width"]),
    )


def canonical_lights(lights: RawLights) -> RawLights:
    """``lights`` in canonical order."""
    li = lights.light_index
    return build_lights(
        light_id=lights.light_id[li],
        x_m=lights.light_xy[li, 0],
        y_m=lights.light_xy[li, 1],
        lane_id=lights.lane_id[li],
        time_ns=lights.time_ns,
        state=lights.state,
    )


def utc_day(time_ns: int) -> str:
    """``YYYY-MM-DD`` (UTC) of a Unix-epoch nanosecond timestamp."""
    seconds = int(time_ns) // 1_000_000_000
    return dt.datetime.fromtimestamp(seconds, tz=dt.timezone.utc).date().isoformat()


def with_canonical_order(log: RawLog) -> RawLog:
    """A copy of ``log`` with tracks and lights in canonical order (the map is kept as is)."""
    return RawLog(
        log_id=log.log_id,
        vehicle_id=log.vehicle_id,
        day=log.day,
        tracks=canonical_tracks(log.tracks),
        map=log.map,
        lights=canonical_lights(log.lights),
        source_format=log.source_format,
    )
