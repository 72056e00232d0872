"""bcsac's own long Parquet layout (``bcsac-parquet``): ``NAME.tracks.parquet`` (one row per
observation), optional ``NAME.map.parquet`` (one row per map feature) and ``NAME.lights.parquet``
(one row per light observation). One file set may hold several logs. See ``docs/formats.md``.

Reading is vectorised with pyarrow + numpy; the only Python loops run over logs and columns.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any, TypeAlias

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from bcsac.ingest.errors import RejectedInput
from bcsac.ingest.formats import _common
from bcsac.schema import AgentType, LightState, MapFeatureType, RawLights, RawLog, RawMap

logger = logging.getLogger(__name__)

FORMAT = "bcsac-parquet"
SUFFIXES = {"tracks": ".tracks.parquet", "map": ".map.parquet", "lights": ".lights.parquet"}


def _meta(table: str) -> dict[bytes, bytes]:
    return {b"bcsac.table": f"raw_{table}".encode(), b"bcsac.schema_version": b"1"}


TRACKS_SCHEMA = pa.schema(
    [
        ("log_id", pa.string()),
        ("vehicle_id", pa.string()),
        ("day", pa.string()),
        ("timestamp_ns", pa.int64()),
        ("track_id", pa.string()),
        ("is_ego", pa.bool_()),
        ("type", pa.string()),
        ("x", pa.float64()),
        ("y", pa.float64()),
        ("heading", pa.float64()),
        ("vx", pa.float64()),
        ("vy", pa.float64()),
        ("length", pa.float32()),
        ("width", pa.float32()),
    ],
    metadata=_meta("tracks"),
)
MAP_SCHEMA = pa.schema(
    [
        ("log_id", pa.string()),
        ("feature_id", pa.int64()),
        ("type", pa.string()),
        ("x", pa.list_(pa.float64())),
        ("y", pa.list_(pa.float64())),
        ("successors", pa.list_(pa.int64())),
    ],
    metadata=_meta("map"),
)
LIGHTS_SCHEMA = pa.schema(
    [
        ("log_id", pa.string()),
        ("timestamp_ns", pa.int64()),
        ("light_id", pa.int64()),
        ("lane_id", pa.int64()),
        ("x", pa.float64()),
        ("y", pa.float64()),
        ("state", pa.string()),
    ],
    metadata=_meta("lights"),
)
SCHEMAS = {"tracks": TRACKS_SCHEMA, "map": MAP_SCHEMA, "lights": LIGHTS_SCHEMA}
OPTIONAL_COLUMNS = {"tracks": ("vx", "vy", "length", "width"), "map": (), "lights": ()}
"""Columns that may be absent (read as all-null)."""


def required_columns(role: str) -> list[str]:
    return [n for n in SCHEMAS[role].names if n not in OPTIONAL_COLUMNS[role]]


def parquet_role(name: str, columns: Sequence[str]) -> str | None:
    """The bcsac table role of a Parquet file (tracks, map, lights) by name or columns, else None.

    A file whose name ends in ``.ROLE.parquet`` is that role; otherwise the role whose required
    columns it has the largest share of, if that share is at least half (ties go to tracks).
    """
    for role, suffix in SUFFIXES.items():
        if name.endswith(suffix):
            return role
    share = {
        r: len(set(required_columns(r)) & set(columns)) / len(required_columns(r)) for r in SCHEMAS
    }
    best = max(SCHEMAS, key=lambda r: share[r])  # first maximum wins: tracks, map, lights
    return best if share[best] >= 0.5 else None


def unit_name(name: str, role: str) -> str:
    """The NAME that groups ``NAME.tracks.parquet`` with its map and lights files."""
    for suffix in (SUFFIXES[role], ".parquet"):
        if name.endswith(suffix):
            return name[: -len(suffix)]
    return name


# ---------------------------------------------------------------- writing


def _masked(values: np.ndarray, missing: np.ndarray, pa_type: pa.DataType) -> pa.Array:
    return pa.array(values, type=pa_type, mask=missing)


def _tracks_table(log: RawLog) -> pa.Table:
    rows = _common.observation_rows(log.tracks)
    order = np.lexsort((log.tracks.track_index, log.tracks.time_ns))
    rows = {k: v[order] for k, v in rows.items()}
    n = order.size
    cols = {
        "log_id": pa.array(np.full(n, log.log_id), pa.string()),
        "vehicle_id": pa.array(np.full(n, log.vehicle_id), pa.string()),
        "day": pa.array(np.full(n, log.day), pa.string()),
        "timestamp_ns": pa.array(rows["time_ns"], pa.int64()),
        "track_id": pa.array(rows["track_id"], pa.string()),
        "is_ego": pa.array(rows["is_ego"], pa.bool_()),
        "type": pa.array(_common.names_from_codes(rows["type_code"], AgentType), pa.string()),
    }
    for name in ("x", "y", "heading", "vx", "vy"):
        cols[name] = _masked(rows[name], np.isnan(rows[name]), pa.float64())
    for name in ("length", "width"):
        cols[name] = _masked(rows[name].astype(np.float32), np.isnan(rows[name]), pa.float32())
    return pa.table(cols, schema=TRACKS_SCHEMA)


def _list_array(values: np.ndarray, offsets: np.ndarray, pa_type: pa.DataType) -> pa.Array:
    return pa.ListArray.from_arrays(pa.array(offsets.astype(np.int32)), pa.array(values, pa_type))


def _map_table(log: RawLog) -> pa.Table:
    m = log.map
    n = m.n_features
    return pa.table(
        {
            "log_id": pa.array(np.full(n, log.log_id), pa.string()),
            "feature_id": pa.array(m.feature_id, pa.int64()),
            "type": pa.array(_common.names_from_codes(m.feature_type, MapFeatureType), pa.string()),
            "x": _list_array(m.points_xy[:, 0], m.offsets, pa.float64()),
            "y": _list_array(m.points_xy[:, 1], m.offsets, pa.float64()),
            "successors": _list_array(m.successor_ids, m.successor_offsets, pa.int64()),
        },
        schema=MAP_SCHEMA,
    )


def _lights_table(log: RawLog) -> pa.Table:
    lights = log.lights
    order = np.lexsort((lights.light_index, lights.time_ns))
    head = lights.light_index[order]
    return pa.table(
        {
            "log_id": pa.array(np.full(order.size, log.log_id), pa.string()),
            "timestamp_ns": pa.array(lights.time_ns[order], pa.int64()),
            "light_id": pa.array(lights.light_id[head], pa.int64()),
            "lane_id": pa.array(lights.lane_id[head], pa.int64()),
            "x": pa.array(lights.light_xy[head, 0], pa.float64()),
            "y": pa.array(lights.light_xy[head, 1], pa.float64()),
            "state": pa.array(
                _common.names_from_codes(lights.state[order], LightState), pa.string()
            ),
        },
        schema=LIGHTS_SCHEMA,
    )


def write_parquet(logs: Sequence[RawLog], stem: Path) -> list[Path]:
    """Write ``logs`` as ``stem.tracks.parquet``, ``stem.map.parquet`` and, when any log has
    lights, ``stem.lights.parquet`` (zstd). Returns the paths written, tracks first."""
    stem = Path(stem)
    tables = {
        "tracks": pa.concat_tables([_tracks_table(log) for log in logs]),
        "map": pa.concat_tables([_map_table(log) for log in logs]),
    }
    if any(log.lights.time_ns.size for log in logs):
        tables["lights"] = pa.concat_tables([_lights_table(log) for log in logs])
    if not logs:
        tables = {role: SCHEMAS[role].empty_table() for role in ("tracks", "map")}
    paths = []
    for role, table in tables.items():
        path = stem.with_name(stem.name + SUFFIXES[role])
        pq.write_table(table, path, compression="zstd")
        paths.append(path)
    return paths


# ---------------------------------------------------------------- reading (IO)


def read_role_table(path: Path, role: str) -> pa.Table:
    """Read one bcsac table's known columns, cast to the layout's types; reject missing columns."""
    names = pq.read_schema(path).names
    missing = [c for c in required_columns(role) if c not in names]
    if missing:
        raise RejectedInput(f"bcsac {role} table is missing column(s): {', '.join(missing)}")
    table = pq.read_table(path, columns=[c for c in SCHEMAS[role].names if c in names])
    columns = {}
    for field in SCHEMAS[role]:
        if field.name not in names:
            columns[field.name] = pa.nulls(table.num_rows, field.type)
            continue
        try:
            columns[field.name] = pc.cast(table[field.name], field.type)
        except (pa.ArrowInvalid, pa.ArrowNotImplementedError, pa.ArrowTypeError) as e:
            got = table.schema.field(field.name).type
            reason = (
                f"column {field.name} of the bcsac {role} table is {got}, expected {field.type}"
            )
            raise RejectedInput(reason) from e
    return pa.table(columns)


# ---------------------------------------------------------------- decoding (pure)


Column: TypeAlias = pa.Array | pa.ChunkedArray


def _floats(column: Column) -> np.ndarray:
    return np.asarray(pc.fill_null(column, np.nan).to_numpy(), np.float64)


def _ints(column: Column, role: str, name: str) -> np.ndarray:
    if column.null_count:
        raise RejectedInput(f"column {name} of the bcsac {role} table has null values")
    return np.asarray(column.to_numpy(), np.int64)


def _strings(column: Column) -> np.ndarray:
    return np.asarray(pc.fill_null(column, "").to_numpy(zero_copy_only=False), np.str_)


def _lists(column: Column) -> tuple[np.ndarray, Column]:
    """Per-row lengths (null list = empty) and the flat values."""
    lengths = np.asarray(pc.fill_null(pc.list_value_length(column), 0).to_numpy(), np.int64)
    return lengths, pc.list_flatten(column)


def _groups(log_id: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
    """Distinct log ids in order of first appearance and the row indices (file order) of each."""
    if log_id.size == 0:
        return log_id, []
    ids, first, inverse = np.unique(log_id, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    rank = np.empty(ids.size, np.int64)
    rank[np.argsort(first)] = np.arange(ids.size)
    order = np.argsort(rank[inverse], kind="stable")
    bounds = np.cumsum(np.bincount(rank[inverse], minlength=ids.size))[:-1]
    return ids[np.argsort(first)], np.split(order, bounds)


def _check_forward(
    log_id: str, is_ego: np.ndarray, track_id: np.ndarray, time_ns: np.ndarray
) -> None:
    """Reject if any track's timestamps decrease in file order."""
    key = np.char.add(np.where(is_ego, "0", "1"), track_id)
    _, track = np.unique(key, return_inverse=True)
    track = track.reshape(-1)
    order = np.argsort(track, kind="stable")  # by track, file order within a track
    back = (np.diff(time_ns[order]) < 0) & (np.diff(track[order]) == 0)
    if back.any():
        bad = track_id[order[int(np.argmax(back)) + 1]]
        raise RejectedInput(f"backward timestamps in track {bad} of log {log_id}")


def _log_from_rows(table: pa.Table, rows: np.ndarray) -> RawLog:
    """The tracks part of one log from its rows (file order) of the tracks table."""
    t = table.take(pa.array(rows))
    log_id = str(t["log_id"][0].as_py())
    is_ego = np.asarray(pc.fill_null(t["is_ego"], False).to_numpy(zero_copy_only=False), bool)
    track_id = _strings(t["track_id"])
    time_ns = _ints(t["timestamp_ns"], "tracks", "timestamp_ns")
    _check_forward(log_id, is_ego, track_id, time_ns)
    tracks = _common.build_tracks(
        is_ego=is_ego,
        track_id=track_id,
        type_code=_common.codes_from_names(_strings(t["type"]), AgentType, "agent type"),
        time_ns=time_ns,
        xy_heading=(_floats(t["x"]), _floats(t["y"]), _floats(t["heading"])),
        v_mps=(_floats(t["vx"]), _floats(t["vy"])),
        size_m=(_floats(t["length"]), _floats(t["width"])),
    )
    return RawLog(
        log_id=log_id,
        vehicle_id=str(t["vehicle_id"][0].as_py()),
        day=str(t["day"][0].as_py()),
        tracks=tracks,
        source_format=FORMAT,
    )


def _map_from_rows(table: pa.Table, rows: np.ndarray) -> RawMap:
    t = table.take(pa.array(rows))
    n_x, x = _lists(t["x"])
    n_y, y = _lists(t["y"])
    if not np.array_equal(n_x, n_y):
        log_id = t["log_id"][0]
        raise RejectedInput(f"a map feature of log {log_id} has x and y of different lengths")
    n_s, succ = _lists(t["successors"])
    return _common.build_map(
        feature_id=_ints(t["feature_id"], "map", "feature_id"),
        feature_type=_common.codes_from_names(
            _strings(t["type"]), MapFeatureType, "map feature type"
        ),
        point_counts=n_x,
        x_m=_floats(x),
        y_m=_floats(y),
        successor_counts=n_s,
        successor_ids=_ints(succ, "map", "successors"),
    )


def _lights_from_rows(table: pa.Table, rows: np.ndarray) -> RawLights:
    t = table.take(pa.array(rows))
    return _common.build_lights(
        light_id=_ints(t["light_id"], "lights", "light_id"),
        x_m=_floats(t["x"]),
        y_m=_floats(t["y"]),
        lane_id=_ints(t["lane_id"], "lights", "lane_id"),
        time_ns=_ints(t["timestamp_ns"], "lights", "timestamp_ns"),
        state=_common.codes_from_names(_strings(t["state"]), LightState, "light state"),
    )


def _roles(paths: Sequence[Path]) -> dict[str, Path]:
    roles: dict[str, Path] = {}
    for path in paths:
        role = parquet_role(path.name, pq.read_schema(path).names)
        if role is None or role in roles:
            raise RejectedInput(f"{path.name} is not a distinct bcsac tracks, map or lights table")
        roles[role] = path
    if "tracks" not in roles:
        raise RejectedInput("bcsac map/lights table without its NAME.tracks.parquet")
    return roles


def _parts(
    path: Path | None, role: str, build: Callable[[pa.Table, np.ndarray], Any]
) -> dict[str, Any]:
    """log_id -> map or lights of that log, from one map/lights table (empty when no file)."""
    if path is None:
        return {}
    table = read_role_table(path, role)
    log_ids, row_groups = _groups(_strings(table["log_id"]))
    return {
        str(log_id): build(table, rows)
        for log_id, rows in zip(log_ids.tolist(), row_groups, strict=True)
    }


def read_parquet_files(paths: Sequence[Path]) -> list[RawLog]:
    """Read one bcsac Parquet unit (a tracks file and optionally its map and lights files)."""
    roles = _roles(paths)
    tracks = read_role_table(roles["tracks"], "tracks")
    _, row_groups = _groups(_strings(tracks["log_id"]))
    logs = [_log_from_rows(tracks, rows) for rows in row_groups]
    maps = _parts(roles.get("map"), "map", _map_from_rows)
    lights = _parts(roles.get("lights"), "lights", _lights_from_rows)
    orphans = sorted((maps.keys() | lights.keys()) - {log.log_id for log in logs})
    if orphans:
        logger.warning(
            "ignoring map/lights rows of logs not in the tracks table: %s", ", ".join(orphans)
        )
    return [
        replace(
            log,
            map=maps.get(log.log_id, RawMap.empty()),
            lights=lights.get(log.log_id, RawLights.empty()),
        )
        for log in logs
    ]


def count_parquet_rows(paths: Sequence[Path]) -> int:
    """Benchmark floor: ``pyarrow.parquet.read_table`` every file; the total row count."""
    return sum(pq.read_table(path).num_rows for path in paths)
