"""``bcsac infer-actions``: fit expert actions to a dataset's agents, shard by shard.

Shards are the ``agents`` part files the manifest lists. :func:`process_shard` reads one of them
(checksum-verified, only the columns it needs), selects the agents to fit, fits them with
:func:`bcsac.inverse_dynamics.fit.fit_in_batches` and writes its ``actions`` part files into
``DS/.actions.partial/actions/split=<split>/`` (named after the agents file) plus a resume marker.
:func:`infer_actions` runs the shards through the stage runner, then moves the finished table to
``DS/actions`` and records it, its config, its inputs and its quality summary in the manifest.

A killed run resumes from its markers; a rerun with the same config on the same agents files does
nothing; another config replaces the table. A shard whose file is corrupt is a reject (listed in
the summary) and the others are still fitted; ``DS/actions`` is never half-written (the protocol:
:mod:`bcsac.datasets.stage`).

Which agents: ``agents="ego"`` fits the logging vehicle; ``"vehicles"`` also every agent of type
``vehicle``. Pedestrians, cyclists and ``other`` objects are never fitted with the car model.
"""

from __future__ import annotations

import hashlib
import logging
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial, reduce
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from bcsac.config import config_hash, to_dict
from bcsac.datasets.io import IngestInfo, read_manifest, schema_version, table_staging
from bcsac.datasets.stage import (
    prepare_staging,
    publish_table,
    read_marker,
    remove_unlisted_parts,
    table_entry,
    up_to_date,
    with_stage,
    write_marker,
    write_table_parts,
)
from bcsac.errors import NotFoundError, RequestError
from bcsac.inverse_dynamics.config import InverseDynamicsConfig
from bcsac.inverse_dynamics.fit import TrackFit, fit_in_batches
from bcsac.inverse_dynamics.quality import empty_quality, merge, shard_quality, summarise
from bcsac.inverse_dynamics.tracks import make_tracks
from bcsac.runner import check_engine, map_shards
from bcsac.schema import ACTIONS_SCHEMA, AgentType, enum_names

log = logging.getLogger(__name__)
STAGE = "infer_actions"
TABLE = "actions"
VEHICLE = enum_names(AgentType)[AgentType.VEHICLE]
AGENT_COLUMNS = [
    "segment_id",
    "agent_index",
    "track_id",
    "type",
    "is_ego",
    "length_m",
    "width_m",
    "x_m",
    "y_m",
    "heading_rad",
    "vx_mps",
    "vy_mps",
    "valid",
]
"""The agents columns the stage reads (all but ``size_default``)."""
STEP_COLUMNS = ("x_m", "y_m", "heading_rad", "vx_mps", "vy_mps", "valid")


@dataclass(frozen=True)
class Shard:
    """One ``agents`` part file, as the manifest lists it."""

    split: str
    path: str
    """Relative to the dataset folder."""
    sha256: str

    @property
    def prefix(self) -> str:
        """Prefix of the shard's actions part files: the agents file's name without suffix."""
        return Path(self.path).stem

    @property
    def name(self) -> str:
        return f"{self.split}-{self.prefix}"


@dataclass(frozen=True)
class StageContext:
    """Everything a shard job needs besides its shard (picklable, for workers and Ray)."""

    ds: Path
    staging: Path
    cfg: InverseDynamicsConfig
    cfg_hash: str
    ingest_hash: str
    dt_s: float
    num_steps: int
    """K, states per track (T = K - 1 actions)."""
    max_rows_per_file: int

    @property
    def groups(self) -> tuple[str, ...]:
        return ("ego",) if self.cfg.agents == "ego" else ("ego", "others")


@dataclass(frozen=True)
class ShardResult:
    """What one shard produced; also its resume marker (less ``resumed``)."""

    name: str
    key: str
    files: list[dict[str, Any]]
    """path (relative to the dataset), split, rows, bytes, sha256 of each part file written."""
    quality: dict[str, Any]
    """The shard's partial summary (see :mod:`bcsac.inverse_dynamics.quality`)."""
    rejects: list[dict[str, str]]
    resumed: bool = False


@dataclass(frozen=True)
class ActionsReport:
    """Summary of a finished ``infer_actions``."""

    ds: str
    up_to_date: bool
    summary: dict[str, Any] = field(default_factory=dict)
    """The manifest's ``quality.actions`` block."""
    rows: dict[str, int] = field(default_factory=dict)
    """Actions rows per split."""
    resumed_shards: int = 0


class ShardRejected(Exception):
    """A shard's agents file cannot be used; ``reason`` says why."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


def plan_shards(manifest: dict[str, Any]) -> list[Shard]:
    """One shard per ``agents`` part file, in manifest order."""
    return [
        Shard(f["split"], f["path"], f["sha256"]) for f in manifest["tables"]["agents"]["files"]
    ]


def inputs_record(shards: list[Shard]) -> dict[str, Any]:
    """The stage's inputs for the manifest: how many agents files, and one hash of them all."""
    h = hashlib.sha256()
    for s in shards:
        h.update(f"{s.split}|{s.path}|{s.sha256}\n".encode())
    return {"table": "agents", "files": len(shards), "sha256": h.hexdigest()}


def shard_key(shard: Shard, ctx: StageContext) -> str:
    """Identity of a shard's work: its agents file (by checksum), the configs, the schema."""
    version = schema_version(ACTIONS_SCHEMA)
    text = f"{ctx.cfg_hash}|{ctx.ingest_hash}|{shard.split}|{shard.path}|{shard.sha256}|{version}"
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def read_agents(path: Path, sha256: str, num_steps: int) -> pa.Table:
    """The needed columns of one agents part file, after checking its bytes against the manifest.

    Raises :class:`ShardRejected` when the file is missing, changed, unreadable or malformed.
    """
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ShardRejected(f"unreadable: {exc}") from exc
    if hashlib.sha256(data).hexdigest() != sha256:
        raise ShardRejected("checksum differs from the manifest (changed or corrupt file)")
    try:
        table = pq.read_table(pa.BufferReader(data), columns=AGENT_COLUMNS)
    except (pa.ArrowException, OSError, ValueError) as exc:
        raise ShardRejected(f"unreadable Parquet: {exc}") from exc
    for name in STEP_COLUMNS:
        lengths = pc.list_value_length(table[name]).to_numpy(zero_copy_only=False)
        if lengths.size and (lengths != num_steps).any():
            raise ShardRejected(f"agent rows whose {name} has not {num_steps} steps")
    return table


def _dense(table: pa.Table, name: str, num_steps: int) -> np.ndarray:
    """A list column of B rows with K entries each -> (B, K) numpy."""
    values = pc.list_flatten(table[name]).to_numpy(zero_copy_only=False)
    return values.reshape(-1, num_steps)


def select_agents(
    agents: pa.Table, cfg: InverseDynamicsConfig, num_steps: int
) -> tuple[pa.Table, dict[str, int]]:
    """The rows to fit, and per group (ego / others) the selected rows skipped as too short.

    ``cfg.agents == "ego"`` selects the ego; ``"vehicles"`` the ego and every ``vehicle`` agent.
    A selected row with fewer than ``cfg.min_valid_steps`` valid steps is skipped.
    """
    is_ego = agents["is_ego"].to_numpy(zero_copy_only=False).astype(bool)
    chosen = is_ego.copy()
    if cfg.agents == "vehicles":
        chosen |= pc.equal(agents["type"], VEHICLE).to_numpy(zero_copy_only=False).astype(bool)
    enough = _dense(agents, "valid", num_steps).sum(axis=1) >= cfg.min_valid_steps
    short = chosen & ~enough
    skipped = {"ego": int((short & is_ego).sum()), "others": int((short & ~is_ego).sum())}
    return agents.filter(pa.array(chosen & enough)), skipped


def _list_array(values: np.ndarray, dtype: Any) -> pa.ListArray:
    """(B, W) -> a list array of B rows with W entries each."""
    n_b, width = values.shape
    offsets = pa.array(np.arange(0, n_b * width + 1, width, dtype=np.int32))
    return pa.ListArray.from_arrays(offsets, pa.array(values.reshape(-1).astype(dtype)))


def actions_table(rows: pa.Table, fit: TrackFit, cfg: InverseDynamicsConfig) -> pa.Table:
    """B fitted agent rows and their fit -> the B-row ``actions`` table (:data:`ACTIONS_SCHEMA`)."""
    f32 = np.float32
    s0 = fit.state0
    wheelbase = cfg.bicycle().wheelbase_m(rows["length_m"].to_numpy())
    cols: dict[str, Any] = {
        c: rows[c].combine_chunks()
        for c in ("segment_id", "agent_index", "track_id", "is_ego", "type")
    }
    cols |= {
        "mode": pa.repeat(pa.scalar(cfg.mode), rows.num_rows),
        "wheelbase_m": pa.array(wheelbase.astype(f32)),
        "s0_x_m": pa.array(s0[:, 0]),
        "s0_y_m": pa.array(s0[:, 1]),
        "s0_heading_rad": pa.array(s0[:, 2].astype(f32)),
        "s0_speed_mps": pa.array(s0[:, 3].astype(f32)),
        "steer_rad": _list_array(fit.actions[..., 0], f32),
        "accel_mps2": _list_array(fit.actions[..., 1], f32),
        "corner_residual_m": _list_array(fit.corner_residual_m, f32),
        "replay_error_m": _list_array(fit.replay_error_m, f32),
        "steer_at_bound": _list_array(fit.at_bound[..., 0], np.bool_),
        "accel_at_bound": _list_array(fit.at_bound[..., 1], np.bool_),
        "valid": _list_array(fit.valid, np.bool_),
        "infeasible": pa.array(fit.infeasible.astype(bool)),
        "iterations": pa.array(fit.iterations.astype(np.int32)),
    }
    return pa.Table.from_arrays([cols[f.name] for f in ACTIONS_SCHEMA], schema=ACTIONS_SCHEMA)


def fit_agents(agents: pa.Table, ctx: StageContext) -> tuple[pa.Table, dict[str, Any]]:
    """One shard's agents table -> its actions table and its partial quality summary."""
    rows, skipped = select_agents(agents, ctx.cfg, ctx.num_steps)
    dense = {c: _dense(rows, c, ctx.num_steps) for c in STEP_COLUMNS}
    sizes = {c: rows[c].to_numpy() for c in ("length_m", "width_m")}
    tracks = make_tracks(**dense, **sizes)
    fit = fit_in_batches(tracks, ctx.cfg, ctx.dt_s)
    table = actions_table(rows, fit, ctx.cfg)
    arrays = {
        "is_ego": rows["is_ego"].to_numpy(zero_copy_only=False).astype(bool),
        "segment_id": rows["segment_id"].to_numpy(zero_copy_only=False),
        "infeasible": fit.infeasible.astype(bool),
        "valid": fit.valid,
        "at_bound": fit.at_bound.any(axis=-1),
        "corner_residual_m": fit.corner_residual_m.astype(np.float32),
        "replay_error_m": fit.replay_error_m.astype(np.float32),
        "state_valid": tracks.valid,
    }
    return table, shard_quality(arrays, skipped, ctx.groups)


def process_shard(shard: Shard, *, ctx: StageContext) -> ShardResult:
    """Fit one shard and write its actions part files and marker into staging (the worker job)."""
    key = shard_key(shard, ctx)
    reused = read_marker(ctx.staging, shard.name, key)
    if reused is not None:
        return ShardResult(**reused, resumed=True)
    try:
        table, quality = fit_agents(
            read_agents(ctx.ds / shard.path, shard.sha256, ctx.num_steps), ctx
        )
    except ShardRejected as exc:
        return _rejected(shard, key, ctx, exc.reason)
    except Exception as exc:  # one bad shard must not stop the stage
        log.debug("fitting %s failed:\n%s", shard.path, traceback.format_exc())
        return _rejected(shard, key, ctx, f"internal error: {type(exc).__name__}: {exc}")
    files = write_table_parts(
        ctx.staging, TABLE, shard.split, table, shard.prefix, ctx.max_rows_per_file
    )
    result = ShardResult(shard.name, key, files, quality, [])
    write_marker(ctx.staging, shard.name, result)
    return result


def _rejected(shard: Shard, key: str, ctx: StageContext, reason: str) -> ShardResult:
    """A rejected shard: no files, no marker (a rerun tries it again)."""
    log.warning("infer-actions rejected %s: %s", shard.path, reason)
    reject = {"path": shard.path, "reason": reason}
    return ShardResult(shard.name, key, [], empty_quality(ctx.groups), [reject])


ProgressFn = Callable[[int, int], None]


def infer_actions(
    ds: Path | str,
    cfg: InverseDynamicsConfig | None = None,
    *,
    workers: int = 1,
    engine: str = "local",
    on_progress: ProgressFn | None = None,
) -> ActionsReport:
    """Fit expert actions to the agents of dataset ``ds`` and publish its ``actions`` table.

    ``on_progress(done_shards, total_shards)`` is called as shards finish. Raises
    FileNotFoundError when ``ds`` is not a dataset, ValueError on a bad engine or worker count.
    """
    cfg = cfg or InverseDynamicsConfig()
    ds = Path(ds)
    check_engine(engine)
    if workers < 1:
        raise RequestError(f"workers must be at least 1, not {workers}")
    if not ds.is_dir():
        raise NotFoundError(f"{ds} does not exist")
    manifest = read_manifest(ds)
    if "agents" not in manifest.get("tables", {}):
        raise NotFoundError(f"{ds} has no agents table; run bcsac ingest first")
    shards = plan_shards(manifest)
    cfg_hash, inputs = config_hash(cfg), inputs_record(shards)
    if _up_to_date(ds, manifest, cfg_hash, inputs):
        log.info("%s actions are up to date; nothing to do", ds)
        entry = manifest["tables"][TABLE]
        return ActionsReport(str(ds), True, manifest["quality"][TABLE], entry["rows"])
    ctx = _context(ds, manifest, cfg, cfg_hash, inputs)
    results = _run_shards(ctx, shards, workers, engine, on_progress)
    summary = _summary(results, ctx, len(shards))
    manifest = with_actions(manifest, results, cfg, cfg_hash, inputs, summary)
    publish_table(ctx.ds, TABLE, manifest)
    rows = manifest["tables"][TABLE]["rows"]
    return ActionsReport(str(ds), False, summary, rows, sum(r.resumed for r in results))


def _run_shards(
    ctx: StageContext,
    shards: list[Shard],
    workers: int,
    engine: str,
    on_progress: ProgressFn | None,
) -> list[ShardResult]:
    done = [0]

    def _done(_: int, __: ShardResult) -> None:
        done[0] += 1
        if on_progress is not None:
            on_progress(done[0], len(shards))

    if on_progress is not None:
        on_progress(0, len(shards))
    job = partial(process_shard, ctx=ctx)
    results = map_shards(job, shards, workers=workers, engine=engine, on_done=_done)
    remove_unlisted_parts(ctx.staging, (TABLE,), [f for r in results for f in r.files])
    return results


def _context(
    ds: Path,
    manifest: dict[str, Any],
    cfg: InverseDynamicsConfig,
    cfg_hash: str,
    inputs: dict[str, Any],
) -> StageContext:
    ingest = IngestInfo.from_manifest(manifest)
    ds = ds.resolve()
    stamp = {"config_hash": cfg_hash, "inputs": inputs}
    return StageContext(
        ds=ds,
        staging=prepare_staging(table_staging(ds, TABLE), stamp),
        cfg=cfg,
        cfg_hash=cfg_hash,
        ingest_hash=ingest.config_hash,
        dt_s=ingest.dt_s,
        num_steps=ingest.num_steps,
        max_rows_per_file=ingest.max_rows_per_file,
    )


def _up_to_date(ds: Path, manifest: dict[str, Any], cfg_hash: str, inputs: dict[str, Any]) -> bool:
    """Same config, same agents files, no rejects last time, and every listed file present."""
    summary = manifest.get("quality", {}).get(TABLE)
    if summary is None or summary.get("rejects"):
        return False
    return up_to_date(ds, manifest, STAGE, {"config_hash": cfg_hash, "inputs": inputs}, (TABLE,))


def _summary(results: list[ShardResult], ctx: StageContext, n_shards: int) -> dict[str, Any]:
    total = reduce(merge, (r.quality for r in results), empty_quality(ctx.groups))
    rejects = [rej for r in results for rej in r.rejects]
    cfg = ctx.cfg
    return summarise(total, mode=cfg.mode, agents=cfg.agents, shards=n_shards, rejects=rejects)


def with_actions(
    manifest: dict[str, Any],
    results: list[ShardResult],
    cfg: InverseDynamicsConfig,
    cfg_hash: str,
    inputs: dict[str, Any],
    summary: dict[str, Any],
) -> dict[str, Any]:
    """A copy of ``manifest`` with the actions table, the stage and its quality block (no
    timestamps: the same inputs and config give the same bytes)."""
    files = [f for r in results for f in r.files]
    splits = list(manifest.get("splits", {})) or sorted({f["split"] for f in files})
    table = table_entry(STAGE, ACTIONS_SCHEMA, files, splits)
    stage = {"config": to_dict(cfg), "config_hash": cfg_hash, "inputs": inputs}
    return with_stage(manifest, STAGE, stage, tables={TABLE: table}, quality={TABLE: summary})


__all__ = [
    "ActionsReport",
    "Shard",
    "ShardResult",
    "StageContext",
    "actions_table",
    "infer_actions",
    "plan_shards",
    "process_shard",
]
