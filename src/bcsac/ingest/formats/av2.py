"""Argoverse 2 motion forecasting (``av2``): ``scenario_<id>.parquet`` + its log map archive.

See ``docs/formats.md`` for the mapping. The scenario table is long (one row per track and
timestep); per-step timestamps are interpolated exactly as the official ``av2`` API does
(``np.linspace(start_timestamp, end_timestamp, num_timestamps)``), then rounded to int64 ns.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from itertools import chain
from operator import itemgetter
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from bcsac.ingest.errors import RejectedInput
from bcsac.ingest.formats import _common
from bcsac.schema import AgentType, MapFeatureType, RawLog, RawMap

FORMAT = "av2"
SCENARIO_PREFIX = "scenario_"
MAP_PREFIX = "log_map_archive_"
EGO_TRACK_ID = "AV"
SCENARIO_COLUMNS = (
    "observed", "track_id", "object_type", "object_category", "timestep", "position_x",
    "position_y", "heading", "velocity_x", "velocity_y", "scenario_id", "start_timestamp",
    "end_timestamp", "num_timestamps", "focal_track_id", "city",
)  # fmt: skip
REQUIRED_COLUMNS = (
    "track_id", "object_type", "timestep", "position_x", "position_y", "heading", "velocity_x",
    "velocity_y", "scenario_id", "start_timestamp", "end_timestamp", "num_timestamps", "city",
)  # fmt: skip
AGENT_TYPES = {
    "vehicle": AgentType.VEHICLE,
    "bus": AgentType.VEHICLE,
    "pedestrian": AgentType.PEDESTRIAN,
    "cyclist": AgentType.CYCLIST,
    "motorcyclist": AgentType.CYCLIST,
}
"""AV2 ``object_type`` -> AgentType; every other type (static, background, construction,
riderless_bicycle, unknown) is OTHER."""
NO_MAP_REASON = "Argoverse 2 scenario without its log_map_archive_*.json"


def is_scenario(name: str, columns: Sequence[str]) -> bool:
    """A Parquet file is an AV2 scenario by name, or by having most of the scenario columns."""
    by_name = name.startswith(SCENARIO_PREFIX) and name.endswith(".parquet")
    return by_name or len(set(SCENARIO_COLUMNS) & set(columns)) >= len(SCENARIO_COLUMNS) / 2


def scenario_key(name: str) -> str:
    """``scenario_<id>.parquet`` -> ``<id>``."""
    stem = name.removesuffix(".parquet")
    return stem.removeprefix(SCENARIO_PREFIX)


def map_key(name: str) -> str:
    """``log_map_archive_<id>.json`` -> ``<id>``."""
    return name.removesuffix(".json").removeprefix(MAP_PREFIX)


def looks_like_map(name: str, head: bytes) -> bool:
    """A JSON file is an AV2 map archive by name, or by an AV2 map key in its first bytes."""
    if name.startswith(MAP_PREFIX) and name.endswith(".json"):
        return True
    keys = (b'"lane_segments"', b'"drivable_areas"', b'"pedestrian_crossings"')
    return any(k in head for k in keys)


# ---------------------------------------------------------------- tracks


def step_times_ns(start: float, end: float, num: int) -> np.ndarray:
    """Per-timestep timestamps, as ``av2.datasets.motion_forecasting.scenario_serialization``."""
    return np.rint(np.linspace(start, end, num=num)).astype(np.int64)


def _agent_codes(object_type: np.ndarray) -> np.ndarray:
    names, inverse = np.unique(object_type, return_inverse=True)
    table = np.array([AGENT_TYPES.get(n, AgentType.OTHER) for n in names.tolist()], np.int8)
    return table[inverse.reshape(-1)] if table.size else np.zeros(0, np.int8)


def decode_scenario(cols: dict[str, np.ndarray], raw_map: RawMap) -> RawLog:
    """The :class:`RawLog` of one scenario from its columns as numpy arrays."""
    if cols["track_id"].size == 0:
        raise RejectedInput("Argoverse 2 scenario has no rows")
    times = step_times_ns(
        float(cols["start_timestamp"][0]),
        float(cols["end_timestamp"][0]),
        int(cols["num_timestamps"][0]),
    )
    step = cols["timestep"].astype(np.int64)
    if step.size and (step.min() < 0 or step.max() >= times.size):
        raise RejectedInput(f"Argoverse 2 timestep outside 0..{times.size - 1}")
    track_id = cols["track_id"].astype(np.str_)
    no_size = np.full(track_id.size, np.nan)
    tracks = _common.build_tracks(
        is_ego=track_id == EGO_TRACK_ID,
        track_id=track_id,
        type_code=_agent_codes(cols["object_type"].astype(np.str_)),
        time_ns=times[step],
        xy_heading=(cols["position_x"], cols["position_y"], cols["heading"]),
        v_mps=(cols["velocity_x"], cols["velocity_y"]),
        size_m=(no_size, no_size),
    )
    return RawLog(
        log_id=str(cols["scenario_id"][0]),
        vehicle_id=f"av2-{cols['city'][0]}",
        day=_common.utc_day(int(times[0])) if times.size else "1970-01-01",
        tracks=tracks,
        map=raw_map,
        source_format=FORMAT,
    )


def read_scenario_columns(path: Path) -> dict[str, np.ndarray]:
    """The required columns of a scenario Parquet file as numpy arrays (nulls -> NaN / "")."""
    names = pq.read_schema(path).names
    missing = [c for c in REQUIRED_COLUMNS if c not in names]
    if missing:
        raise RejectedInput(f"Argoverse 2 scenario is missing column(s): {', '.join(missing)}")
    table = pq.read_table(path, columns=list(REQUIRED_COLUMNS))
    out = {}
    for name in REQUIRED_COLUMNS:
        column = table[name]
        if pa.types.is_string(column.type) or pa.types.is_large_string(column.type):
            column = pc.fill_null(column, "")
        elif column.null_count and name in ("timestep", "num_timestamps"):
            raise RejectedInput(f"Argoverse 2 column {name} has null values")
        out[name] = column.to_numpy(zero_copy_only=False)
    return out


# ---------------------------------------------------------------- map


def _polylines_xy(polylines: list[list[dict[str, float]]]) -> tuple[np.ndarray, np.ndarray]:
    """Per-polyline vertex counts and the (P, 2) vertices of ``[[{x, y, z}, ...], ...]``."""
    counts = np.fromiter(map(len, polylines), np.int64, len(polylines))
    points = list(chain.from_iterable(polylines))
    x = np.fromiter(map(itemgetter("x"), points), np.float64, len(points))
    y = np.fromiter(map(itemgetter("y"), points), np.float64, len(points))
    return counts, np.stack([x, y], axis=1)


def close_rings(counts: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Append each polyline's first vertex to its end where the polyline is not yet closed."""
    if len(xy) == 0:
        return counts, xy.reshape(0, 2)
    offsets = _common.csr_offsets(counts)
    first = xy[np.minimum(offsets[:-1], len(xy) - 1)]
    last = xy[np.maximum(offsets[1:] - 1, 0)]
    add = (counts > 0) & np.any(first != last, axis=1)
    new_offsets = _common.csr_offsets(counts + add)
    out = np.empty((int(new_offsets[-1]), 2))
    out[np.arange(len(xy)) + np.repeat(new_offsets[:-1] - offsets[:-1], counts)] = xy
    out[new_offsets[1:][add] - 1] = first[add]
    return counts + add, out


def orient_ccw(counts: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Reverse the closed rings whose signed (shoelace) area is negative, so all run CCW."""
    feature = np.repeat(np.arange(counts.size), counts)
    cross = xy[:-1, 0] * xy[1:, 1] - xy[1:, 0] * xy[:-1, 1]
    same = feature[:-1] == feature[1:] if feature.size else np.zeros(0, bool)
    area2 = np.bincount(feature[:-1][same], weights=cross[same], minlength=counts.size)
    offsets = _common.csr_offsets(counts)
    flip = np.repeat(area2 < 0, counts)
    start, stop = np.repeat(offsets[:-1], counts), np.repeat(offsets[1:], counts)
    index = np.arange(len(xy))
    return xy[np.where(flip, start + stop - 1 - index, index)]


def _crosswalk_rings(crossings: list[dict[str, Any]]) -> list[list[dict[str, float]]]:
    """edge1 followed by edge2 reversed, per crossing."""
    return [c["edge1"] + c["edge2"][::-1] for c in crossings]


def decode_map(doc: dict[str, Any]) -> RawMap:
    """AV2 log map archive -> RawMap: lanes, then road edges (CCW rings), then crosswalks."""
    lanes = list(doc.get("lane_segments", {}).values())
    areas = list(doc.get("drivable_areas", {}).values())
    crossings = list(doc.get("pedestrian_crossings", {}).values())
    n_lane, xy_lane = _polylines_xy(list(map(itemgetter("centerline"), lanes)))
    n_area, xy_area = close_rings(*_polylines_xy(list(map(itemgetter("area_boundary"), areas))))
    xy_area = orient_ccw(n_area, xy_area)
    n_cross, xy_cross = close_rings(*_polylines_xy(_crosswalk_rings(crossings)))
    successors = [list(lane.get("successors") or []) for lane in lanes]
    kinds = (MapFeatureType.LANE_CENTERLINE, MapFeatureType.ROAD_EDGE, MapFeatureType.CROSSWALK)
    sizes = (len(lanes), len(areas), len(crossings))
    feature_type = np.repeat(np.array(kinds, np.int8), sizes)
    n_succ = np.fromiter(map(len, successors), np.int64, len(successors))
    xy = np.concatenate([xy_lane, xy_area, xy_cross])
    return _common.build_map(
        feature_id=np.asarray(
            list(map(itemgetter("id"), chain(lanes, areas, crossings))), np.int64
        ),
        feature_type=feature_type,
        point_counts=np.concatenate([n_lane, n_area, n_cross]),
        x_m=xy[:, 0],
        y_m=xy[:, 1],
        successor_counts=np.concatenate([n_succ, np.zeros(len(areas) + len(crossings), np.int64)]),
        successor_ids=np.asarray(list(chain.from_iterable(successors)), np.int64),
    )


def read_map(path: Path) -> RawMap:
    try:
        with open(path, "rb") as f:
            doc = json.load(f)
        return decode_map(doc)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise RejectedInput(f"malformed Argoverse 2 log map archive {path.name}: {e}") from e
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        reason = f"malformed Argoverse 2 log map archive {path.name}: {type(e).__name__} {e}"
        raise RejectedInput(reason) from e


def read_av2(paths: Sequence[Path]) -> RawLog:
    """Read one AV2 unit: ``(scenario parquet, map json)``."""
    if len(paths) < 2:
        raise RejectedInput(NO_MAP_REASON)
    return decode_scenario(read_scenario_columns(paths[0]), read_map(paths[1]))


def count_av2_rows(paths: Sequence[Path]) -> int:
    """Benchmark floor: ``pyarrow.parquet.read_table`` the scenario and ``json.load`` the map;
    the scenario's row count plus one per JSON document."""
    n = pq.read_table(paths[0]).num_rows
    for path in paths[1:]:
        with open(path, "rb") as f:
            json.load(f)
        n += 1
    return n
