"""Format-independent assembly of :class:`~bcsac.schema.RawLog` parts from flat arrays.

Every reader decodes its files into flat per-observation numpy arrays and hands them to the
builders here, so all formats agree on one *canonical* layout:

* tracks: the ego first, then the other tracks sorted by ``track_id``; observations sorted by
  ``(track_index, time_ns)`` (rows of one track and time keep their input order); a track's type
  is that of its earliest observation; its box size is the median of its rows that have one, else
  :data:`~bcsac.schema.DEFAULT_BOX_SIZE_M` for its type (``size_default=True``);
* lights: signal heads sorted by ``light_id`` (position and lane from the head's earliest
  observation); observations sorted by ``(time_ns, light_index)``;
* map: features in source order, CSR offsets built from per-feature counts.

Everything is vectorised: the only Python loops run over enum members or distinct names. Names
(track ids, enum names) travel as int codes into a small name array, so no step sorts or compares
per-row strings; the order of observations comes from one stable radix sort by track
(:func:`group_by_track`) whenever each track's rows already arrive in time order.
"""

from __future__ import annotations

import datetime as dt
import enum
from dataclasses import dataclass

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


def distinct_codes(codes: np.ndarray, dictionary: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Re-code ``codes`` (indices into ``dictionary``, which may be unsorted and repeat names) as
    int32 indices into the sorted distinct names; returns ``(codes, names)``."""
    names, inverse = np.unique(np.asarray(dictionary, np.str_), return_inverse=True)
    return inverse.reshape(-1).astype(np.int32)[codes], names


def enum_codes(
    codes: np.ndarray, dictionary: np.ndarray, kind: type[enum.IntEnum], what: str
) -> np.ndarray:
    """int8 enum code of each row from name codes into ``dictionary`` (lower-case enum names);
    a name that some row uses and that is no member of ``kind`` rejects the input."""
    lookup = {name: code for code, name in enumerate(enum_names(kind)) if name}
    names = np.asarray(dictionary, np.str_).tolist()
    if not set(names) <= lookup.keys():  # only then count which names rows use
        used = np.bincount(codes, minlength=len(names)).tolist()
        unknown = sorted({n for n, u in zip(names, used, strict=True) if u} - lookup.keys())
        if unknown:
            known = ", ".join(sorted(lookup))
            raise RejectedInput(
                f"unknown {what} {', '.join(map(repr, unknown))}; expected one of {known}"
            )
    table = np.array([lookup.get(n, 0) for n in names], np.int8)
    return table[codes] if table.size else np.zeros(0, np.int8)


def codes_from_names(names: np.ndarray, kind: type[enum.IntEnum], what: str) -> np.ndarray:
    """Lower-case enum names -> int8 codes; an unknown name rejects the input."""
    dictionary, inverse = np.unique(np.asarray(names, dtype=np.str_), return_inverse=True)
    return enum_codes(inverse.reshape(-1), dictionary, kind, what)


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


def grouped_median(values: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """:func:`group_median` (float64) of rows already grouped: group ``g`` is the next
    ``counts[g] > 0`` rows. Groups whose non-NaN values are all equal (the usual case: one box
    size per track) cost two ``reduceat`` passes; only the others are sorted."""
    if values.size == 0:
        return np.zeros(counts.size)
    starts = np.cumsum(counts) - counts
    low = np.fmin.reduceat(values, starts)  # NaN only where the whole group is NaN
    varies = low < np.fmax.reduceat(values, starts)
    median = low.astype(np.float64)
    if varies.any():
        rows = np.repeat(varies, counts)
        group = np.repeat(np.arange(int(varies.sum())), counts[varies])
        median[varies] = group_median(group, values[rows], int(varies.sum()))
    return median


@dataclass(frozen=True)
class TrackKeys:
    """Canonical numbering of the tracks of per-observation rows (see :func:`track_keys`)."""

    index: np.ndarray
    """(N,) int32: canonical track of each row."""
    track_id: np.ndarray
    """(T,) str: id of each track."""
    is_ego: np.ndarray
    """(T,) bool."""
    counts: np.ndarray
    """(T,) int64: rows of each track."""

    @property
    def n_tracks(self) -> int:
        return int(self.track_id.size)


def track_keys(is_ego: np.ndarray, name_code: np.ndarray, names: np.ndarray) -> TrackKeys:
    """Tracks of rows given as ``(is_ego, names[name_code])``: ego tracks first, then the others,
    each sorted by name. ``names`` may be unsorted and repeat names; per-row work is one
    bincount and one gather, the sort runs over the distinct (is_ego, code) pairs only."""
    k = int(len(names))
    key = np.asarray(name_code, np.int64) + k * ~np.asarray(is_ego, bool)
    rows = np.bincount(key, minlength=2 * k)
    used = np.flatnonzero(rows)
    used_names = np.asarray(names, np.str_)[used % max(k, 1)]
    pair = np.char.add(np.where(used < k, "0", "1"), used_names)  # ego first, then by name
    _, first, track = np.unique(pair, return_index=True, return_inverse=True)
    track = track.reshape(-1).astype(np.int32)
    renumber = np.zeros(2 * k, np.int32)
    renumber[used] = track
    return TrackKeys(
        index=renumber[key],
        track_id=used_names[first],
        is_ego=used[first] < k,
        counts=np.bincount(track, rows[used], minlength=first.size).astype(np.int64),
    )


@dataclass(frozen=True)
class Grouping:
    """Rows sorted by ``(track, time)``: see :func:`group_by_track`."""

    order: np.ndarray
    """(N,) stable permutation of the rows."""
    counts: np.ndarray
    """(T,) rows per track; ``order`` holds track 0's rows first, then track 1's, ..."""
    time_ns: np.ndarray
    """(N,) int64: ``time_ns[order]``."""


def group_by_track(keys: TrackKeys, time_ns: np.ndarray) -> tuple[Grouping, int]:
    """Group rows by track with one stable radix sort (input order within a track), and the first
    position in that order where a track's time goes backward (-1 if none, and then the grouping
    sorts by ``(track, time)``)."""
    n = keys.n_tracks
    small = np.uint8 if n <= 1 << 8 else np.uint16 if n <= 1 << 16 else np.int32
    order = np.argsort(keys.index.astype(small), kind="stable")  # radix sort for <= 16 bits
    counts = keys.counts
    time = np.asarray(time_ns, np.int64)[order]
    back = time[1:] < time[:-1]
    back[np.cumsum(counts)[:-1] - 1] = False  # a new track may start earlier
    return Grouping(order, counts, time), int(np.argmax(back)) + 1 if back.any() else -1


def sort_by_track_time(keys: TrackKeys, time_ns: np.ndarray) -> Grouping:
    """The stable :class:`Grouping` by ``(track, time)``: one radix sort when each track's rows
    already come in time order, else a lexsort."""
    grouping, backward = group_by_track(keys, time_ns)
    if backward < 0:
        return grouping
    order = np.lexsort((time_ns, keys.index))
    return Grouping(order, grouping.counts, np.asarray(time_ns, np.int64)[order])


def assemble_tracks(
    keys: TrackKeys,
    grouping: Grouping,
    *,
    type_code: np.ndarray,
    xy_heading: tuple[np.ndarray, np.ndarray, np.ndarray],
    v_mps: tuple[np.ndarray, np.ndarray],
    size_m: tuple[np.ndarray, np.ndarray],
) -> RawTracks:
    """:class:`RawTracks` from per-row arrays (input order), their :class:`TrackKeys` and the
    :class:`Grouping` that sorts them (NaN size = none in the source)."""
    order, counts = grouping.order, grouping.counts
    track_type = np.asarray(type_code, np.int8)[order[np.cumsum(counts) - counts]]  # earliest
    length = grouped_median(np.asarray(size_m[0])[order], counts)
    width = grouped_median(np.asarray(size_m[1])[order], counts)
    size_default = np.isnan(length) | np.isnan(width)

    def rows(values: np.ndarray) -> np.ndarray:
        return np.take(np.asarray(values, np.float64), order)

    return RawTracks(
        track_id=keys.track_id,
        track_type=track_type,
        is_ego=keys.is_ego,
        length_m=np.where(size_default, _DEFAULT_LENGTH_M[track_type], length).astype(np.float32),
        width_m=np.where(size_default, _DEFAULT_WIDTH_M[track_type], width).astype(np.float32),
        size_default=size_default,
        track_index=np.repeat(np.arange(keys.n_tracks, dtype=np.int32), counts),
        time_ns=grouping.time_ns,
        x_m=rows(xy_heading[0]),
        y_m=rows(xy_heading[1]),
        heading_rad=rows(xy_heading[2]),
        vx_mps=rows(v_mps[0]),
        vy_mps=rows(v_mps[1]),
    )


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
    """Canonical :class:`RawTracks` from per-observation arrays (NaN size = none in the source);
    ``track_id`` holds each row's name (readers with dictionary-coded names call
    :func:`track_keys` and :func:`assemble_tracks` directly)."""
    names, name_code = np.unique(np.asarray(track_id, dtype=np.str_), return_inverse=True)
    keys = track_keys(np.asarray(is_ego, bool), name_code.reshape(-1), names)
    return assemble_tracks(
        keys,
        sort_by_track_time(keys, time_ns),
        type_code=type_code,
        xy_heading=xy_heading,
        v_mps=v_mps,
        size_m=size_m,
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
