"""The contract between stages: in-memory log types and the Arrow schemas on disk.

Two layers live here.

* :class:`RawLog` is what every reader produces and every writer consumes: one driving log at its
  native rate, as flat numpy arrays (one entry per observation), before resampling.
* The ``*_SCHEMA`` objects are the Arrow schemas of the tables a dataset folder holds. Each carries
  ``bcsac.table`` and ``bcsac.schema_version`` in its metadata; a stage that changes a table bumps
  that version.

Enumerations are stored as small integers in memory and as their lower-case names on disk, so the
Parquet files read naturally in polars, DuckDB or pandas.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa

__all__ = [
    "AgentType",
    "MapFeatureType",
    "LightState",
    "RawTracks",
    "RawMap",
    "RawLights",
    "RawLog",
    "SEGMENTS_SCHEMA",
    "AGENTS_SCHEMA",
    "MAP_SCHEMA",
    "LIGHTS_SCHEMA",
    "ACTIONS_SCHEMA",
    "INGEST_TABLES",
    "DATASET_TABLES",
    "DEFAULT_BOX_SIZE_M",
    "enum_names",
]


class AgentType(enum.IntEnum):
    """Kind of a tracked object."""

    OTHER = 0
    VEHICLE = 1
    PEDESTRIAN = 2
    CYCLIST = 3


class MapFeatureType(enum.IntEnum):
    """Kind of a map polyline.

    ``ROAD_EDGE`` polylines bound the drivable surface and are oriented so that the drivable surface
    lies on their **left** (closed boundaries run counter-clockwise around the drivable area).
    ``LANE_CENTERLINE`` polylines run in the direction of travel.
    """

    OTHER = 0
    LANE_CENTERLINE = 1
    ROAD_EDGE = 2
    CROSSWALK = 3
    STOP_LINE = 4


class LightState(enum.IntEnum):
    """State of one traffic light (signal head) at one time."""

    UNKNOWN = 0
    RED = 1
    YELLOW = 2
    GREEN = 3


DEFAULT_BOX_SIZE_M: dict[AgentType, tuple[float, float]] = {
    AgentType.VEHICLE: (4.7, 1.9),
    AgentType.PEDESTRIAN: (0.6, 0.6),
    AgentType.CYCLIST: (1.8, 0.7),
    AgentType.OTHER: (1.0, 1.0),
}
"""(length_m, width_m) where a source has no box sizes (Argoverse 2); see ``size_default``."""


def enum_names(kind: type[enum.IntEnum]) -> list[str]:
    """Lower-case member names indexed by value, for integer code -> on-disk string."""
    names = [""] * (max(m.value for m in kind) + 1)
    for member in kind:
        names[member.value] = member.name.lower()
    return names


def _frozen_array(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class RawTracks:
    """All object observations of one log, at the source's native timestamps.

    ``T`` tracks, ``N`` observations; observation ``i`` belongs to track ``track_index[i]``.
    Observations need not be sorted. Track 0..T-1 metadata is per track.
    """

    track_id: np.ndarray
    """(T,) str: the source's id of each track (the ego's is ``"ego"`` unless the source says)."""
    track_type: np.ndarray
    """(T,) int8: :class:`AgentType` of each track."""
    is_ego: np.ndarray
    """(T,) bool: exactly one track is the logging vehicle."""
    length_m: np.ndarray
    """(T,) float32: box length."""
    width_m: np.ndarray
    """(T,) float32: box width."""
    size_default: np.ndarray
    """(T,) bool: box size came from :data:`DEFAULT_BOX_SIZE_M`, not from the source."""
    track_index: np.ndarray
    """(N,) int32: track of each observation."""
    time_ns: np.ndarray
    """(N,) int64: timestamp of each observation, ns since the Unix epoch."""
    x_m: np.ndarray
    """(N,) float64: position, map frame."""
    y_m: np.ndarray
    """(N,) float64: position, map frame."""
    heading_rad: np.ndarray
    """(N,) float64: yaw of the box's long axis, map frame, any branch."""
    vx_mps: np.ndarray
    """(N,) float64: velocity, map frame (NaN where the source has none)."""
    vy_mps: np.ndarray
    """(N,) float64: velocity, map frame (NaN where the source has none)."""

    def __post_init__(self) -> None:
        for name in self.__dataclass_fields__:
            object.__setattr__(self, name, _frozen_array(np.asarray(getattr(self, name))))

    @property
    def n_tracks(self) -> int:
        return int(self.track_id.shape[0])

    @property
    def n_obs(self) -> int:
        return int(self.time_ns.shape[0])


@dataclass(frozen=True)
class RawMap:
    """Map polylines in CSR layout: feature ``f`` owns ``points_xy[offsets[f]:offsets[f+1]]``.

    Lane connectivity is a second CSR: lane ``f``'s successor feature ids are
    ``successor_ids[successor_offsets[f]:successor_offsets[f+1]]`` (empty for non-lanes).
    """

    feature_id: np.ndarray
    """(F,) int64: the source's id of each feature (unique within a log)."""
    feature_type: np.ndarray
    """(F,) int8: :class:`MapFeatureType`."""
    offsets: np.ndarray
    """(F+1,) int64: CSR offsets into ``points_xy``."""
    points_xy: np.ndarray
    """(P, 2) float64: polyline vertices, map frame, m."""
    successor_offsets: np.ndarray
    """(F+1,) int64: CSR offsets into ``successor_ids``."""
    successor_ids: np.ndarray
    """(S,) int64: feature ids of successor lanes."""

    def __post_init__(self) -> None:
        for name in self.__dataclass_fields__:
            object.__setattr__(self, name, _frozen_array(np.asarray(getattr(self, name))))

    @property
    def n_features(self) -> int:
        return int(self.feature_id.shape[0])

    @staticmethod
    def empty() -> RawMap:
        zero = np.zeros(1, np.int64)
        return RawMap(
            feature_id=np.zeros(0, np.int64),
            feature_type=np.zeros(0, np.int8),
            offsets=zero,
            points_xy=np.zeros((0, 2)),
            successor_offsets=zero,
            successor_ids=np.zeros(0, np.int64),
        )


@dataclass(frozen=True)
class RawLights:
    """Traffic-light observations: ``L`` signal heads, ``K`` (head, time, state) observations."""

    light_id: np.ndarray
    """(L,) int64: id of each signal head."""
    light_xy: np.ndarray
    """(L, 2) float64: position of each head (its stop point), m."""
    lane_id: np.ndarray
    """(L,) int64: the lane feature the head controls, -1 if unknown."""
    light_index: np.ndarray
    """(K,) int32: head of each observation."""
    time_ns: np.ndarray
    """(K,) int64: timestamp of each observation."""
    state: np.ndarray
    """(K,) int8: :class:`LightState`."""

    def __post_init__(self) -> None:
        for name in self.__dataclass_fields__:
            object.__setattr__(self, name, _frozen_array(np.asarray(getattr(self, name))))

    @staticmethod
    def empty() -> RawLights:
        return RawLights(
            light_id=np.zeros(0, np.int64),
            light_xy=np.zeros((0, 2)),
            lane_id=np.zeros(0, np.int64),
            light_index=np.zeros(0, np.int32),
            time_ns=np.zeros(0, np.int64),
            state=np.zeros(0, np.int8),
        )


@dataclass(frozen=True)
class RawLog:
    """One driving log as a reader returns it, before resampling."""

    log_id: str
    """Unique id of the log (stable across renderings of the same content)."""
    vehicle_id: str
    """Id of the logging vehicle; with ``day`` it decides the train/test split."""
    day: str
    """Calendar day of the log, ``YYYY-MM-DD`` (UTC)."""
    tracks: RawTracks
    map: RawMap = field(default_factory=RawMap.empty)
    lights: RawLights = field(default_factory=RawLights.empty)
    source_format: str = ""
    """Which reader produced it: ``bcsac-mcap``, ``bcsac-parquet``, ``av2``."""


def _meta(table: str, version: int) -> dict[bytes, bytes]:
    return {b"bcsac.table": table.encode(), b"bcsac.schema_version": str(version).encode()}


SEGMENTS_SCHEMA = pa.schema(
    [
        pa.field("segment_id", pa.string(), nullable=False),
        pa.field("log_id", pa.string(), nullable=False),
        pa.field("vehicle_id", pa.string(), nullable=False),
        pa.field("day", pa.string(), nullable=False),
        pa.field("source_format", pa.string(), nullable=False),
        pa.field("t0_ns", pa.int64(), nullable=False),
        pa.field("dt_s", pa.float64(), nullable=False),
        pa.field("num_steps", pa.int32(), nullable=False),
        pa.field("num_agents", pa.int32(), nullable=False),
        pa.field("route_x_m", pa.list_(pa.float64()), nullable=False),
        pa.field("route_y_m", pa.list_(pa.float64()), nullable=False),
    ],
    metadata=_meta("segments", 1),
)
"""One row per segment. The route is the ego's logged path extended along lanes.

There is no ``split`` column: the folder ``split=<name>`` holds it, so hive-partitioned readers
(pyarrow datasets, polars, DuckDB) add it as a column without a clash."""

AGENTS_SCHEMA = pa.schema(
    [
        pa.field("segment_id", pa.string(), nullable=False),
        pa.field("agent_index", pa.int32(), nullable=False),
        pa.field("track_id", pa.string(), nullable=False),
        pa.field("type", pa.string(), nullable=False),
        pa.field("is_ego", pa.bool_(), nullable=False),
        pa.field("size_default", pa.bool_(), nullable=False),
        pa.field("length_m", pa.float32(), nullable=False),
        pa.field("width_m", pa.float32(), nullable=False),
        pa.field("x_m", pa.list_(pa.float64()), nullable=False),
        pa.field("y_m", pa.list_(pa.float64()), nullable=False),
        pa.field("heading_rad", pa.list_(pa.float32()), nullable=False),
        pa.field("vx_mps", pa.list_(pa.float32()), nullable=False),
        pa.field("vy_mps", pa.list_(pa.float32()), nullable=False),
        pa.field("valid", pa.list_(pa.bool_()), nullable=False),
    ],
    metadata=_meta("agents", 1),
)
"""One row per (segment, agent); agent 0 is the ego; every list has ``num_steps`` entries."""

MAP_SCHEMA = pa.schema(
    [
        pa.field("segment_id", pa.string(), nullable=False),
        pa.field("feature_id", pa.int64(), nullable=False),
        pa.field("type", pa.string(), nullable=False),
        pa.field("x_m", pa.list_(pa.float64()), nullable=False),
        pa.field("y_m", pa.list_(pa.float64()), nullable=False),
    ],
    metadata=_meta("map", 1),
)
"""One row per (segment, map polyline), clipped to a radius around the ego path."""

LIGHTS_SCHEMA = pa.schema(
    [
        pa.field("segment_id", pa.string(), nullable=False),
        pa.field("light_id", pa.int64(), nullable=False),
        pa.field("lane_id", pa.int64(), nullable=False),
        pa.field("x_m", pa.float64(), nullable=False),
        pa.field("y_m", pa.float64(), nullable=False),
        pa.field("state", pa.list_(pa.string()), nullable=False),
    ],
    metadata=_meta("traffic_lights", 1),
)
"""One row per (segment, signal head); ``state`` has ``num_steps`` entries."""

ACTIONS_SCHEMA = pa.schema(
    [
        pa.field("segment_id", pa.string(), nullable=False),
        pa.field("agent_index", pa.int32(), nullable=False),
        pa.field("track_id", pa.string(), nullable=False),
        pa.field("is_ego", pa.bool_(), nullable=False),
        pa.field("type", pa.string(), nullable=False),
        pa.field("mode", pa.string(), nullable=False),
        pa.field("wheelbase_m", pa.float32(), nullable=False),
        pa.field("s0_x_m", pa.float64(), nullable=False),
        pa.field("s0_y_m", pa.float64(), nullable=False),
        pa.field("s0_heading_rad", pa.float32(), nullable=False),
        pa.field("s0_speed_mps", pa.float32(), nullable=False),
        pa.field("steer_rad", pa.list_(pa.float32()), nullable=False),
        pa.field("accel_mps2", pa.list_(pa.float32()), nullable=False),
        pa.field("corner_residual_m", pa.list_(pa.float32()), nullable=False),
        pa.field("replay_error_m", pa.list_(pa.float32()), nullable=False),
        pa.field("steer_at_bound", pa.list_(pa.bool_()), nullable=False),
        pa.field("accel_at_bound", pa.list_(pa.bool_()), nullable=False),
        pa.field("valid", pa.list_(pa.bool_()), nullable=False),
        pa.field("infeasible", pa.bool_(), nullable=False),
        pa.field("iterations", pa.int32(), nullable=False),
    ],
    metadata=_meta("actions", 1),
)
"""One row per fitted (segment, agent), written by ``bcsac infer-actions``.

``T = num_steps - 1`` actions per row: ``steer_rad`` (front tire angle), ``accel_mps2``, their
``*_at_bound`` flags, ``corner_residual_m`` and ``valid`` (the log holds both ends of the step) have
``T`` entries; ``replay_error_m`` has ``T + 1`` (one per state). ``s0_*`` is the start state of the
open-loop replay; ``mode`` is ``smooth`` or ``per-step``."""

LABELS_SCHEMA = pa.schema(
    [
        pa.field("segment_id", pa.string(), nullable=False),
        pa.field("label", pa.int8(), nullable=False),
        pa.field("source", pa.string(), nullable=False),
        pa.field("collision", pa.bool_(), nullable=True),
        pa.field("near_miss", pa.bool_(), nullable=True),
    ],
    metadata=_meta("difficulty_labels", 1),
)
"""One row per labelled segment, written by ``bcsac difficulty label`` / ``import-labels``.

``label`` is 1 for a hard segment. ``source`` is ``planner:<name>`` (re-simulated with that
planner: ``collision`` / ``near_miss`` say what it did) or ``user`` (imported; those two are null).
Imported labels win where both exist."""

DIFFICULTY_SCHEMA = pa.schema(
    [
        pa.field("segment_id", pa.string(), nullable=False),
        pa.field("score", pa.float32(), nullable=False),
        pa.field("model", pa.string(), nullable=False),
    ],
    metadata=_meta("difficulty", 1),
)
"""One row per segment, written by ``bcsac difficulty score``: the model's predicted probability
that the segment is hard, and the model's id (a hash of its weights, statistics, features)."""

FEATURES_SCHEMA = pa.schema(
    [
        pa.field("segment_id", pa.string(), nullable=False),
        pa.field("vehicle_day", pa.string(), nullable=False),
        pa.field("features", pa.list_(pa.float32()), nullable=False),
    ],
    metadata=_meta("difficulty_features", 1),
)
"""One row per segment, written by the first difficulty step that needs them (``bcsac difficulty
train`` or ``score``): the segment's ``vehicle_id|day`` (the unit of validation hold-out) and the
logged-scene features the classifier reads, in the order the
manifest's ``stages.difficulty_features.config.feature_names`` lists (see
``docs/difficulty.md``). A cache: it is recomputed when the ``agents`` / ``segments`` tables or
the feature settings change."""

BUCKETS_SCHEMA = pa.schema(
    [
        pa.field("segment_id", pa.string(), nullable=False),
        pa.field("bucket", pa.string(), nullable=False),
        pa.field("score", pa.float32(), nullable=False),
        pa.field("percentile", pa.float32(), nullable=False),
    ],
    metadata=_meta("buckets", 1),
)
"""One row per (segment, bucket) membership, written by ``bcsac bucket``: a Top1 segment has rows
for ``top1``, ``top10``, ``top50`` and ``all``. ``percentile`` (0-100) is the segment's score
percentile in the reference set."""

INGEST_TABLES: dict[str, pa.Schema] = {
    "segments": SEGMENTS_SCHEMA,
    "agents": AGENTS_SCHEMA,
    "map": MAP_SCHEMA,
    "traffic_lights": LIGHTS_SCHEMA,
}
"""Tables that ``bcsac ingest`` writes, by folder name."""

DATASET_TABLES: dict[str, pa.Schema] = {
    **INGEST_TABLES,
    "actions": ACTIONS_SCHEMA,
    "difficulty_labels": LABELS_SCHEMA,
    "difficulty_features": FEATURES_SCHEMA,
    "difficulty": DIFFICULTY_SCHEMA,
    "buckets": BUCKETS_SCHEMA,
}
"""Every table a dataset folder may hold, by folder name (ingest's and the later stages')."""
