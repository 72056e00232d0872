"""Difficulty labels: re-simulate every segment with a reference planner, or import a user's file.

A planner label is 1 when the planner, driving the ego in log playback (every other agent replays
its log), collides (``label_on_collision``) or comes closer than ``label_near_miss_m`` to another
box (``label_on_near_miss``; a collision is a near miss too) at some step. Imported labels win over
planner labels for the segments both have.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pacsv
import pyarrow.parquet as pq

from bcsac.difficulty.config import DifficultyConfig
from bcsac.errors import DataError, NotFoundError
from bcsac.schema import LABELS_SCHEMA
from bcsac.sim.config import SimConfig
from bcsac.sim.load import iter_scene_batches
from bcsac.sim.policies import make_policy
from bcsac.sim.rollout import run_episodes, split_size

log = logging.getLogger(__name__)

USER_SOURCE = "user"


def planner_source(planner: str) -> str:
    """The ``source`` of a planner label: ``planner:<name>``."""
    return f"planner:{planner}"


def labels_table(
    segment_ids: np.ndarray,
    collision: np.ndarray,
    near_miss: np.ndarray,
    cfg: DifficultyConfig,
) -> pa.Table:
    """Per-segment planner outcomes (N,) each -> :data:`LABELS_SCHEMA` rows sorted by id."""
    ids = np.asarray(segment_ids).astype(str)
    collision, near_miss = np.asarray(collision, bool), np.asarray(near_miss, bool)
    hard = (collision & cfg.label_on_collision) | (near_miss & cfg.label_on_near_miss)
    order = np.argsort(ids, kind="stable")
    return pa.Table.from_arrays(
        [
            pa.array(ids[order], pa.string()),
            pa.array(hard[order].astype(np.int8), pa.int8()),
            pa.array(np.full(len(ids), planner_source(cfg.planner), dtype=object), pa.string()),
            pa.array(collision[order], pa.bool_()),
            pa.array(near_miss[order], pa.bool_()),
        ],
        schema=LABELS_SCHEMA,
    )


def label_segments(
    ds: Path | str,
    split: str,
    cfg: DifficultyConfig | None = None,
    on_progress: Callable[[int, int], None] | None = None,
) -> pa.Table:
    """Re-simulate every segment of ``split`` with ``cfg.planner``, ``cfg.batch_size`` segments
    at a time on ``cfg.device`` -> :data:`LABELS_SCHEMA` table sorted by segment id.

    ``on_progress(done_segments, total_segments)`` after each batch."""
    cfg = cfg or DifficultyConfig()
    sim_cfg = SimConfig(near_miss_m=cfg.label_near_miss_m)
    policy = make_policy(cfg.planner)
    total = split_size(ds, split)
    ids: list[str] = []
    collision: list[np.ndarray] = []
    near_miss: list[np.ndarray] = []
    if total:
        batches = iter_scene_batches(ds, split, cfg.batch_size, cfg=sim_cfg, device=cfg.device)
        for scene in batches:
            episode = run_episodes(scene, policy, sim_cfg).episode
            ids += list(scene.segment_id)
            collision.append(episode.collision.cpu().numpy())
            near_miss.append(episode.near_miss.cpu().numpy())
            if on_progress is not None:
                on_progress(len(ids), total)
    log.info("labelled %d %s segments with %s", len(ids), split, cfg.planner)

    def joined(parts: list[np.ndarray]) -> np.ndarray:
        return np.concatenate(parts) if parts else np.zeros(0, bool)

    return labels_table(np.asarray(ids, dtype=object), joined(collision), joined(near_miss), cfg)


def _read_user_file(path: Path) -> pa.Table:
    if not path.is_file():
        raise NotFoundError(f"label file {path} does not exist")
    name = path.name.lower()
    try:
        if name.endswith((".csv", ".csv.gz", ".tsv")):
            opts = pacsv.ParseOptions(delimiter="\t" if name.endswith(".tsv") else ",")
            types = pacsv.ConvertOptions(column_types={"segment_id": pa.string()})
            return pacsv.read_csv(path, parse_options=opts, convert_options=types)
        return pq.read_table(path)
    except (pa.ArrowException, OSError) as exc:
        kind = "CSV" if name.endswith((".csv", ".csv.gz", ".tsv")) else "Parquet"
        raise DataError(f"{path}: not a readable {kind} label file ({exc})") from exc


def _label_values(column: pa.ChunkedArray, path: Path) -> np.ndarray:
    """A label column (bool, integers or floats of 0 / 1) -> (N,) int8; ValueError otherwise."""
    if column.null_count:
        raise DataError(f"{path}: {column.null_count} row(s) without a label")
    kind = column.type
    if not (pa.types.is_boolean(kind) or pa.types.is_integer(kind) or pa.types.is_floating(kind)):
        raise DataError(f"{path}: label must be 0/1 or true/false, not {kind}")
    values = column.to_numpy(zero_copy_only=False).astype(np.float64)
    bad = ~np.isin(values, (0.0, 1.0))
    if bad.any():
        shown = ", ".join(str(v) for v in np.unique(values[bad])[:5])
        raise DataError(f"{path}: label must be 0 or 1; found {shown}")
    return values.astype(np.int8)


def import_labels(path: Path | str) -> pa.Table:
    """A user's label file -> :data:`LABELS_SCHEMA` table (source ``user``) sorted by id.

    Parquet, or CSV/TSV by suffix (``.csv``, ``.csv.gz``, ``.tsv``), with columns ``segment_id``
    and ``label`` (0/1 integers, or booleans); other columns are ignored. ValueError for a
    missing column, a null or other label value, or a repeated segment id."""
    path = Path(path)
    table = _read_user_file(path)
    missing = [c for c in ("segment_id", "label") if c not in table.column_names]
    if missing:
        raise DataError(
            f"{path}: missing column(s) {', '.join(missing)}; a label file needs segment_id and "
            f"label (it has {', '.join(table.column_names) or 'none'})"
        )
    if table["segment_id"].null_count:
        raise DataError(f"{path}: {table['segment_id'].null_count} row(s) without a segment_id")
    ids = pc.cast(table["segment_id"], pa.string()).to_numpy(zero_copy_only=False).astype(str)
    label = _label_values(table["label"], path)
    uniq, counts = np.unique(ids, return_counts=True)
    if (counts > 1).any():
        shown = ", ".join(uniq[counts > 1][:5])
        raise DataError(f"{path}: segment ids repeat: {shown}")
    order = np.argsort(ids, kind="stable")
    n = len(ids)
    return pa.Table.from_arrays(
        [
            pa.array(ids[order], pa.string()),
            pa.array(label[order], pa.int8()),
            pa.array(np.full(n, USER_SOURCE, dtype=object), pa.string()),
            pa.nulls(n, pa.bool_()),
            pa.nulls(n, pa.bool_()),
        ],
        schema=LABELS_SCHEMA,
    )


def merge_labels(planner: pa.Table, user: pa.Table) -> pa.Table:
    """Planner and user labels (:data:`LABELS_SCHEMA`) -> one row per segment, the user's row
    where both have one, sorted by segment id."""
    user_ids = pc.cast(user["segment_id"], pa.string())
    keep = pc.invert(pc.is_in(planner["segment_id"], value_set=user_ids.combine_chunks()))
    merged = pa.concat_tables([planner.filter(keep).cast(LABELS_SCHEMA), user.cast(LABELS_SCHEMA)])
    return merged.sort_by("segment_id")


def label_array(labels: pa.Table, segment_ids: np.ndarray) -> np.ndarray:
    """(N,) int8 label of each of ``segment_ids`` from a labels table, -1 where it has none."""
    ids = labels["segment_id"].to_numpy(zero_copy_only=False).astype(str)
    values = labels["label"].to_numpy().astype(np.int8)
    order = np.argsort(ids)
    wanted = np.asarray(segment_ids).astype(str)
    pos = np.searchsorted(ids[order], wanted).clip(0, max(len(ids) - 1, 0))
    if not len(ids):
        return np.full(len(wanted), -1, np.int8)
    found = ids[order][pos] == wanted
    return np.where(found, values[order][pos], -1).astype(np.int8)


__all__ = [
    "USER_SOURCE",
    "import_labels",
    "label_array",
    "label_segments",
    "labels_table",
    "merge_labels",
    "planner_source",
]
