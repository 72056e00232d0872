"""Reading the logged scenes the difficulty features are computed from (the IO of
:mod:`bcsac.difficulty.features`, whose maths is pure numpy).

:func:`iter_shard_scenes` reads only the columns it needs from the ``agents`` table, one part
file at a time (a segment whose rows continue into the next file of its ingest shard is carried
over), plus each segment's route from the ``segments`` files of the same shard; ingest shards are
the unit of work (:func:`shard_jobs`), so several processes can share a split.
:func:`segment_features` runs them and returns every segment's features.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from bcsac.datasets.api import SegmentArrays
from bcsac.datasets.io import IngestInfo, read_manifest
from bcsac.difficulty.config import DifficultyConfig
from bcsac.difficulty.features import (
    FEATURE_NAMES,
    TYPE_NAMES,
    LoggedScenes,
    compute_features,
)
from bcsac.errors import DataError, NotFoundError
from bcsac.runner import map_shards

log = logging.getLogger(__name__)

AGENT_COLUMNS = [
    "segment_id",
    "agent_index",
    "type",
    "length_m",
    "width_m",
    "x_m",
    "y_m",
    "heading_rad",
    "vx_mps",
    "vy_mps",
    "valid",
]
"""The ``agents`` columns the features read (not track ids, flags or ``size_default``)."""
SEGMENT_COLUMNS = ["segment_id", "vehicle_id", "day", "route_x_m", "route_y_m"]
"""The ``segments`` columns the features read."""


def _dense_steps(column: pa.ChunkedArray, num_steps: int, stride: int = 1) -> np.ndarray:
    """A list column of B rows with K entries each -> (B, ceil(K / stride)), every stride-th."""
    values = pc.list_flatten(column).to_numpy(zero_copy_only=False).reshape(-1, num_steps)
    return values[:, ::stride]


def _type_codes(column: pa.ChunkedArray) -> np.ndarray:
    lookup = {n: i for i, n in enumerate(TYPE_NAMES)}
    uniq, inv = np.unique(column.to_numpy(zero_copy_only=False).astype(str), return_inverse=True)
    return np.array([lookup.get(u, 0) for u in uniq], np.int8)[inv]


def _segment_rows(agents: pa.Table) -> tuple[np.ndarray, np.ndarray]:
    """Segment ids in order of appearance (S,) and each row's segment (B,); ValueError when the
    rows of one segment are not contiguous."""
    seg_of_row = agents["segment_id"].to_numpy(zero_copy_only=False).astype(str)
    first = np.r_[True, seg_of_row[1:] != seg_of_row[:-1]] if len(seg_of_row) else np.zeros(0, bool)
    segment_id = seg_of_row[first]
    if len(np.unique(segment_id)) != len(segment_id):
        raise DataError("agents rows of one segment are not contiguous")
    return segment_id, np.cumsum(first) - 1


def scenes_from_tables(
    agents: pa.Table, routes: pa.Table, num_steps: int, dt_s: float, stride: int = 1
) -> LoggedScenes:
    """Agents rows (:data:`AGENT_COLUMNS`, a segment's rows contiguous) and the segments' route
    rows -> :class:`LoggedScenes` in the agents' segment order, sampled every ``stride`` steps."""
    segment_id, row = _segment_rows(agents)
    slot = agents["agent_index"].to_numpy().astype(np.int64)
    steps = np.arange(0, num_steps, stride)
    shape = (len(segment_id), int(slot.max()) + 1 if len(slot) else 1, len(steps))
    valid_rows = _dense_steps(agents["valid"], num_steps, stride)
    x_rows = _dense_steps(agents["x_m"], num_steps, stride)
    y_rows = _dense_steps(agents["y_m"], num_steps, stride)
    ego = slot == 0
    origin = np.zeros((shape[0], 2))
    origin[row[ego]] = np.stack([x_rows[ego, 0], y_rows[ego, 0]], axis=1)
    valid = np.zeros(shape, bool)
    valid[row, slot] = valid_rows
    xy = np.zeros(shape + (2,), np.float32)
    vel = np.zeros(shape + (2,), np.float32)
    heading = np.zeros(shape, np.float32)
    for axis, rows in enumerate((x_rows, y_rows)):
        xy[row, slot, :, axis] = np.where(valid_rows, rows - origin[row, axis : axis + 1], 0.0)
    for axis, name in enumerate(("vx_mps", "vy_mps")):
        vel[row, slot, :, axis] = _dense_steps(agents[name], num_steps, stride)
    heading[row, slot] = _dense_steps(agents["heading_rad"], num_steps, stride)
    agent_type = np.zeros(shape[:2], np.int8)
    agent_type[row, slot] = _type_codes(agents["type"])
    size = np.zeros(shape[:2] + (2,), np.float32)
    size[row, slot, 0] = agents["length_m"].to_numpy()
    size[row, slot, 1] = agents["width_m"].to_numpy()
    route_xy, route_valid = _routes(routes, segment_id, origin)
    return LoggedScenes(
        segment_id=segment_id,
        xy_m=xy,
        heading_rad=heading,
        vel_mps=vel,
        valid=valid,
        agent_type=agent_type,
        size_m=size,
        route_xy_m=route_xy,
        route_valid=route_valid,
        dt_s=dt_s,
        steps=steps,
        num_steps=num_steps,
    )


def _routes(
    routes: pa.Table, segment_id: np.ndarray, origin: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Route rows (segment_id, route_x_m, route_y_m) -> (S, R, 2) float32 relative to ``origin``
    and (S, R) valid, in ``segment_id`` order (a segment without a route row gets none)."""
    ids = routes["segment_id"].to_numpy(zero_copy_only=False).astype(str)
    lengths = pc.list_value_length(routes["route_x_m"]).to_numpy(zero_copy_only=False)
    offsets = np.r_[0, np.cumsum(lengths)].astype(np.int64)
    order = np.argsort(ids)
    pos = np.searchsorted(ids[order], segment_id).clip(0, max(len(ids) - 1, 0))
    src = order[pos] if len(ids) else np.zeros(len(segment_id), np.int64)
    found = ids[src] == segment_id if len(ids) else np.zeros(len(segment_id), bool)
    count = np.where(found, lengths[src] if len(ids) else 0, 0)
    width = int(count.max()) if len(count) else 0
    valid = np.arange(width)[None, :] < count[:, None]
    take = np.where(valid, offsets[src][:, None] + np.arange(width)[None, :], 0)
    xy = np.zeros((len(segment_id), width, 2), np.float32)
    if valid.any():
        for axis, name in enumerate(("route_x_m", "route_y_m")):
            flat = pc.list_flatten(routes[name]).to_numpy()
            xy[..., axis] = np.where(valid, flat[take] - origin[:, axis : axis + 1], 0.0)
    return xy, valid


def scenes_from_arrays(arrays: SegmentArrays, stride: int = 1) -> LoggedScenes:
    """A split read with :func:`bcsac.datasets.load_segments` -> :class:`LoggedScenes` sampled
    every ``stride`` steps (the whole split in memory; :func:`iter_logged_scenes` reads file by
    file)."""
    origin = np.stack([arrays.x_m[:, 0, 0], arrays.y_m[:, 0, 0]], axis=1)
    xy = np.stack([arrays.x_m, arrays.y_m], axis=-1) - origin[:, None, None]
    route = np.where(arrays.route_valid[..., None], arrays.route_xy - origin[:, None], 0.0)
    scenes = LoggedScenes(
        segment_id=np.asarray(arrays.segment_id).astype(str),
        xy_m=np.where(arrays.valid[..., None], xy, 0.0).astype(np.float32),
        heading_rad=arrays.heading_rad.astype(np.float32),
        vel_mps=np.stack([arrays.vx_mps, arrays.vy_mps], axis=-1).astype(np.float32),
        valid=arrays.valid,
        agent_type=arrays.agent_type,
        size_m=np.stack([arrays.length_m, arrays.width_m], axis=-1).astype(np.float32),
        route_xy_m=route.astype(np.float32),
        route_valid=arrays.route_valid,
        dt_s=float(arrays.dt_s),
        steps=np.arange(arrays.x_m.shape[2]),
        num_steps=int(arrays.x_m.shape[2]),
    )
    return scenes.every(stride)


def _split_files(manifest: dict, table: str, split: str) -> list[str]:
    entry = manifest.get("tables", {}).get(table)
    if entry is None:
        raise NotFoundError(f"the dataset has no {table} table; run bcsac ingest first")
    return [f["path"] for f in entry["files"] if f["split"] == split]


def _shard_prefix(path: str) -> str:
    """``.../part-00003-001.parquet`` -> ``part-00003`` (the ingest shard)."""
    return Path(path).stem.rsplit("-", 1)[0]


@dataclass(frozen=True)
class ShardJob:
    """The ``agents`` part files of one ingest shard and split, and what reading them needs
    (picklable: the unit of work of :func:`segment_features`)."""

    ds: Path
    agents_files: tuple[str, ...]
    """Relative paths, in manifest order."""
    segments_files: tuple[str, ...]
    """The shard's ``segments`` files (the routes)."""
    num_steps: int
    dt_s: float
    cfg: DifficultyConfig


def shard_jobs(ds: Path | str, split: str, cfg: DifficultyConfig | None = None) -> list[ShardJob]:
    """One job per ingest shard (``part-<shard>-<k>.parquet`` files) of the split."""
    ds = Path(ds)
    manifest = read_manifest(ds)
    ingest = IngestInfo.from_manifest(manifest)
    files = _split_files(manifest, "agents", split)
    seg_files = _split_files(manifest, "segments", split)
    prefixes = list(dict.fromkeys(_shard_prefix(f) for f in files))
    return [
        ShardJob(
            ds=ds,
            agents_files=tuple(f for f in files if _shard_prefix(f) == prefix),
            segments_files=tuple(f for f in seg_files if _shard_prefix(f) == prefix),
            num_steps=ingest.num_steps,
            dt_s=ingest.dt_s,
            cfg=cfg or DifficultyConfig(),
        )
        for prefix in prefixes
    ]


ROUTE_COLUMNS = ["segment_id", "route_x_m", "route_y_m"]


def iter_shard_scenes(job: ShardJob) -> Iterator[LoggedScenes]:
    """One shard's segments as :class:`LoggedScenes` sampled every ``job.cfg.time_stride``
    steps, one agents file at a time; the rows of a segment that continue into the next file are
    carried over, so each segment comes exactly once."""
    routes = pa.concat_tables(
        [pq.read_table(job.ds / p, columns=ROUTE_COLUMNS) for p in job.segments_files]
    )
    carry: pa.Table | None = None
    for k, path in enumerate(job.agents_files):
        table = pq.read_table(job.ds / path, columns=AGENT_COLUMNS)
        if carry is not None:
            table = pa.concat_tables([carry, table])
        ready, carry = table, None
        if k + 1 < len(job.agents_files) and table.num_rows:
            ready, carry = _hold_last_segment(table)
        if ready.num_rows:
            stride = job.cfg.time_stride
            yield scenes_from_tables(ready, routes, job.num_steps, job.dt_s, stride)


def shard_features(job: ShardJob) -> tuple[np.ndarray, np.ndarray]:
    """One shard's segment ids (N,) and features (N, F) float32 (the worker function)."""
    ids, xs = [], []
    for scenes in iter_shard_scenes(job):
        ids.append(scenes.segment_id)
        xs.append(compute_features(scenes, job.cfg))
    if not ids:
        return np.zeros(0, str), np.zeros((0, len(FEATURE_NAMES)), np.float32)
    return np.concatenate(ids), np.concatenate(xs)


def iter_logged_scenes(ds: Path | str, split: str, stride: int = 1) -> Iterator[LoggedScenes]:
    """Every segment of the split as :class:`LoggedScenes` sampled every ``stride`` steps,
    shard by shard and file by file (memory bounded by one agents part file)."""
    for job in shard_jobs(ds, split, DifficultyConfig(time_stride=stride)):
        yield from iter_shard_scenes(job)


def _hold_last_segment(table: pa.Table) -> tuple[pa.Table, pa.Table]:
    """Split off the rows of the table's last segment (they may continue in the next file)."""
    ids = table["segment_id"].to_numpy(zero_copy_only=False)
    start = int(np.flatnonzero(ids != ids[-1])[-1]) + 1 if (ids != ids[-1]).any() else 0
    return table.slice(0, start), table.slice(start)


def segment_keys(ds: Path | str, split: str) -> tuple[np.ndarray, np.ndarray]:
    """Sorted segment ids (N,) of a split and their ``vehicle_id|day`` keys (N,)."""
    manifest = read_manifest(Path(ds))
    paths = _split_files(manifest, "segments", split)
    cols = ["segment_id", "vehicle_id", "day"]
    if not paths:
        return np.zeros(0, str), np.zeros(0, str)
    seg = pa.concat_tables([pq.read_table(Path(ds) / p, columns=cols) for p in paths])
    seg = seg.sort_by("segment_id")
    ids = seg["segment_id"].to_numpy(zero_copy_only=False).astype(str)
    veh = seg["vehicle_id"].to_numpy(zero_copy_only=False).astype(str)
    day = seg["day"].to_numpy(zero_copy_only=False).astype(str)
    return ids, np.char.add(np.char.add(veh, "|"), day)


def segment_features(
    ds: Path | str,
    split: str,
    cfg: DifficultyConfig | None = None,
    on_progress: Callable[[int, int], None] | None = None,
    workers: int = 1,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Features of every segment of a split -> (segment_ids (N,) sorted, vehicle-day keys (N,),
    X (N, F) float32 with columns :data:`FEATURE_NAMES`).

    Ingest shards are the unit of work, run by :func:`bcsac.runner.map_shards` on ``workers``
    processes; ``on_progress(done_shards, total_shards)`` is called as they finish."""
    cfg = cfg or DifficultyConfig()
    ids, keys = segment_keys(ds, split)
    jobs = shard_jobs(ds, split, cfg)
    done = [0]

    def _done(_: int, __: object) -> None:
        done[0] += 1
        if on_progress is not None:
            on_progress(done[0], len(jobs))

    parts = map_shards(shard_features, jobs, workers=workers, on_done=_done)
    seg = np.concatenate([p[0] for p in parts]) if parts else np.zeros(0, str)
    x = np.concatenate([p[1] for p in parts]) if parts else np.zeros((0, len(FEATURE_NAMES)))
    order = np.argsort(seg, kind="stable")
    seg, x = seg[order], x[order].astype(np.float32)
    if len(seg) != len(ids) or (seg != ids).any():
        raise DataError(f"split {split!r}: the agents table does not cover the segments table")
    return ids, keys, x


__all__ = [
    "AGENT_COLUMNS",
    "SEGMENT_COLUMNS",
    "ShardJob",
    "iter_logged_scenes",
    "iter_shard_scenes",
    "scenes_from_arrays",
    "scenes_from_tables",
    "segment_features",
    "segment_keys",
    "shard_features",
    "shard_jobs",
]
