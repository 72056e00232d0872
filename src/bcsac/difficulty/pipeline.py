"""The difficulty stages on a dataset folder: label, train, score, bucket.

Each stage reads what earlier stages wrote and adds to the dataset without rewriting anything
else:

- :func:`label` -> table ``difficulty_labels`` (both splits), stage ``difficulty_label``;
- :func:`train` -> ``DS/models/difficulty.pt``, stage ``difficulty_train``, ``quality.difficulty``;
- :func:`score` -> table ``difficulty`` (both splits), stage ``difficulty_score``;
- :func:`bucket` -> table ``buckets`` (both splits), ``DS/plots/buckets.png``, stage ``bucket``,
  ``quality.buckets``.

A table is written into ``DS/.<table>.partial/`` and moved into place together with the new
manifest by :func:`bcsac.datasets.stage.publish_table`, so a reader sees the complete old or the
complete new table. Every stage records its config, the config's hash and
one hash of its inputs (the part files it read, by checksum); rerun with the same inputs and
config it does nothing. The manifest holds no timestamps.
"""

from __future__ import annotations

import hashlib
import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from bcsac.config import config_hash
from bcsac.datasets import stage
from bcsac.datasets.api import read_table
from bcsac.datasets.io import (
    IngestInfo,
    read_manifest,
    schema_version,
    sha256_file,
    table_staging,
    write_atomic,
)
from bcsac.difficulty.buckets import (
    ALL,
    DEFAULT_TOPS,
    SplitScores,
    bucket_name,
    bucket_summary,
    bucket_table,
    percentile_of,
    plot_buckets,
    thresholds,
)
from bcsac.difficulty.config import DifficultyConfig, feature_config
from bcsac.difficulty.evaluate import binary_metrics
from bcsac.difficulty.feature_io import segment_features, shard_jobs
from bcsac.difficulty.features import FEATURE_NAMES
from bcsac.difficulty.labels import import_labels, label_array, label_segments, merge_labels
from bcsac.difficulty.model import load_model, model_format, save_model, train_model
from bcsac.difficulty.score import check_feature_names, score_segments
from bcsac.errors import DataError, NotFoundError
from bcsac.schema import BUCKETS_SCHEMA, DIFFICULTY_SCHEMA, FEATURES_SCHEMA, LABELS_SCHEMA

log = logging.getLogger(__name__)

SPLITS = ("train", "test")
LABELS_TABLE, SCORES_TABLE, BUCKETS_TABLE = "difficulty_labels", "difficulty", "buckets"
FEATURES_TABLE = STAGE_FEATURES = "difficulty_features"
STAGE_LABEL, STAGE_TRAIN = "difficulty_label", "difficulty_train"
STAGE_SCORE, STAGE_BUCKET = "difficulty_score", "bucket"
MODEL_PATH = "models/difficulty.pt"
"""Where :func:`train` saves the model, relative to the dataset."""
PLOT_PATH = "plots/buckets.png"
"""Where :func:`bucket` saves its plot, relative to the dataset."""
SIM_TABLES = ("segments", "agents", "map", "traffic_lights", "actions")
"""Tables the simulator reads (``actions`` when present: the fitted start state)."""
FEATURE_TABLES = ("segments", "agents")
ProgressFn = Callable[[int, int], None]


# ----------------------------------------------------------------------------- manifest helpers


def inputs_record(manifest: dict[str, Any], tables: tuple[str, ...]) -> dict[str, Any]:
    """The part files of ``tables`` (those the manifest has), as one hash of split, path and
    checksum, for a stage's ``inputs``."""
    have = [t for t in tables if t in manifest.get("tables", {})]
    h = hashlib.sha256()
    n = 0
    for table in have:
        for f in manifest["tables"][table]["files"]:
            h.update(f"{table}|{f['split']}|{f['path']}|{f['sha256']}\n".encode())
            n += 1
    return {"tables": have, "files": n, "sha256": h.hexdigest()}


def _stage_entry(config: dict[str, Any], inputs: dict[str, Any], **extra: Any) -> dict[str, Any]:
    return {"config": config, "config_hash": config_hash(config), "inputs": inputs, **extra}


def _require(manifest: dict[str, Any], ds: Path, table: str, hint: str) -> None:
    if table not in manifest.get("tables", {}):
        raise NotFoundError(f"{ds} has no {table} table; run {hint} first")


def _dataset(ds: Path | str) -> tuple[Path, dict[str, Any]]:
    ds = Path(ds)
    if not ds.is_dir():
        raise NotFoundError(f"{ds} does not exist")
    return ds, read_manifest(ds)


def _splits(manifest: dict[str, Any]) -> list[str]:
    return list(manifest.get("splits", {})) or list(SPLITS)


def publish_table(
    ds: Path,
    table: str,
    schema: pa.Schema,
    per_split: dict[str, pa.Table],
    stage_name: str,
    entry: dict[str, Any],
    quality: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Write ``per_split`` tables as ``DS/<table>/split=<s>/part-00000-NNN.parquet`` through a
    staging folder, record the table, the stage entry and ``quality`` (``{key: block}``) in the
    manifest, and move the table into place; returns the new manifest."""
    manifest = read_manifest(ds)
    max_rows = IngestInfo.from_manifest(manifest).max_rows_per_file
    staging = stage.prepare_staging(table_staging(ds, table), None)
    files = []
    for split, rows in per_split.items():
        rows = rows.cast(schema).replace_schema_metadata(schema.metadata)
        files += stage.write_table_parts(staging, table, split, rows, "part-00000", max_rows)
    tables = {table: stage.table_entry(stage_name, schema, files, per_split)}
    out = stage.with_stage(manifest, stage_name, entry, tables=tables, quality=quality)
    stage.publish_table(ds, table, out)
    return out


# ----------------------------------------------------------------------------- label


def _user_labels_by_split(ds: Path, splits: list[str], path: Path) -> dict[str, pa.Table]:
    """The user's labels of each split's segments (ids in no split are dropped, with a
    warning)."""
    user = import_labels(path)
    out, matched = {}, 0
    for split in splits:
        ids = read_table(ds, "segments", split, columns=["segment_id"])["segment_id"]
        rows = user.filter(pc.is_in(user["segment_id"], value_set=ids.combine_chunks()))
        out[split] = rows
        matched += rows.num_rows
    if matched < user.num_rows:
        log.warning(
            "%d of %d imported labels name segments that %s does not have; ignored",
            user.num_rows - matched,
            user.num_rows,
            ds,
        )
    if matched == 0:
        raise DataError(f"none of the {user.num_rows} segment ids in {path} is in {ds}")
    return out


def _label_summary(per_split: dict[str, pa.Table]) -> dict[str, Any]:
    out = {}
    for split, t in per_split.items():
        label = t["label"].to_numpy().astype(np.int64)
        user = np.asarray(t["source"].to_pylist()) == "user"
        col = np.asarray(t["collision"].to_pylist(), dtype=object)
        nm = np.asarray(t["near_miss"].to_pylist(), dtype=object)
        out[split] = {
            "segments": int(t.num_rows),
            "positives": int(label.sum()),
            "label_rate": round(float(label.mean()), 6) if len(label) else None,
            "collisions": int(sum(v is True for v in col)),
            "near_misses": int(sum(v is True for v in nm)),
            "user_labels": int(user.sum()),
        }
    return out


def label(
    ds: Path | str,
    cfg: DifficultyConfig | None = None,
    *,
    on_progress: ProgressFn | None = None,
    import_path: Path | str | None = None,
) -> dict[str, Any]:
    """Label every segment of both splits by re-simulating it with ``cfg.planner`` and, with
    ``import_path``, merge a user's label file over them (user labels win); writes the
    ``difficulty_labels`` table. Returns ``{"up_to_date": bool, "splits": {split: counts}}``
    (also ``quality.difficulty_labels``). ``on_progress(done, total)`` counts segments."""
    cfg = cfg or DifficultyConfig()
    ds, manifest = _dataset(ds)
    _require(manifest, ds, "agents", "bcsac ingest")
    inputs = inputs_record(manifest, SIM_TABLES)
    if import_path is not None:
        inputs["user_labels"] = {
            "name": Path(import_path).name,
            "sha256": sha256_file(Path(import_path)),
        }
    entry = _stage_entry(cfg.stage_config("label"), inputs)
    if stage.up_to_date(ds, manifest, STAGE_LABEL, entry, (LABELS_TABLE,)):
        log.info("%s difficulty labels are up to date; nothing to do", ds)
        return {"up_to_date": True, "splits": manifest["quality"][LABELS_TABLE]}
    splits = _splits(manifest)
    user = _user_labels_by_split(ds, splits, Path(import_path)) if import_path else {}
    total = sum(int(manifest["splits"].get(s, {}).get("segments", 0)) for s in splits)
    per_split, done = {}, 0
    for split in splits:
        per_split[split] = label_segments(
            ds, split, cfg, _offset_progress(on_progress, done, total)
        )
        done += per_split[split].num_rows
        if split in user:
            per_split[split] = merge_labels(per_split[split], user[split])
    summary = _label_summary(per_split)
    publish_table(
        ds, LABELS_TABLE, LABELS_SCHEMA, per_split, STAGE_LABEL, entry, {LABELS_TABLE: summary}
    )
    return {"up_to_date": False, "splits": summary}


# ----------------------------------------------------------------------------- features


def _features_entry(manifest: dict[str, Any], cfg: DifficultyConfig) -> dict[str, Any]:
    config = {
        **cfg.stage_config("features"),
        "feature_names": list(FEATURE_NAMES),
        "schema_version": schema_version(FEATURES_SCHEMA),
    }
    return _stage_entry(config, inputs_record(manifest, FEATURE_TABLES))


def features(
    ds: Path | str,
    cfg: DifficultyConfig | None = None,
    *,
    on_progress: ProgressFn | None = None,
    workers: int = 1,
) -> dict[str, Any]:
    """Compute the logged-scene features of every segment and cache them in the
    ``difficulty_features`` table (skipped while the table matches the ``agents`` and
    ``segments`` tables and the feature settings). Returns ``{"up_to_date", "rows"}``;
    ``on_progress(done, total)`` counts ingest shards."""
    cfg = cfg or DifficultyConfig()
    ds, manifest = _dataset(ds)
    _require(manifest, ds, "agents", "bcsac ingest")
    entry = _features_entry(manifest, cfg)
    if stage.up_to_date(ds, manifest, STAGE_FEATURES, entry, (FEATURES_TABLE,)):
        return {"up_to_date": True, "rows": manifest["tables"][FEATURES_TABLE]["rows"]}
    splits = _splits(manifest)
    shards = {s: len(shard_jobs(ds, s, cfg)) for s in splits}
    per_split, done = {}, 0
    for split in splits:
        progress = _offset_progress(on_progress, done, sum(shards.values()))
        ids, keys, x = segment_features(ds, split, cfg, progress, workers)
        done += shards[split]
        values = pa.FixedSizeListArray.from_arrays(
            pa.array(x.reshape(-1), pa.float32()), len(FEATURE_NAMES)
        )
        per_split[split] = pa.Table.from_arrays(
            [
                pa.array(ids, pa.string()),
                pa.array(keys, pa.string()),
                values.cast(pa.list_(pa.float32())),
            ],
            schema=FEATURES_SCHEMA,
        )
    publish_table(ds, FEATURES_TABLE, FEATURES_SCHEMA, per_split, STAGE_FEATURES, entry)
    return {"up_to_date": False, "rows": {s: t.num_rows for s, t in per_split.items()}}


def cached_features(
    ds: Path,
    split: str,
    cfg: DifficultyConfig,
    workers: int = 1,
    on_progress: ProgressFn | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(segment ids (N,) sorted, vehicle-day keys (N,), X (N, F) float32) of a split, from the
    ``difficulty_features`` table (computed first by :func:`features` when missing or stale)."""
    features(ds, cfg, workers=workers, on_progress=on_progress)
    table = read_table(ds, FEATURES_TABLE, split).sort_by("segment_id")
    ids = table["segment_id"].to_numpy(zero_copy_only=False).astype(str)
    keys = table["vehicle_day"].to_numpy(zero_copy_only=False).astype(str)
    flat = pc.list_flatten(table["features"]).to_numpy()
    return ids, keys, flat.astype(np.float32, copy=False).reshape(len(ids), len(FEATURE_NAMES))


# ----------------------------------------------------------------------------- train


def _labelled_features(
    ds: Path, split: str, cfg: DifficultyConfig, workers: int = 1
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(ids, vehicle-day keys, X, y) of the split's labelled segments."""
    ids, keys, x = cached_features(ds, split, cfg, workers)
    y = label_array(read_table(ds, LABELS_TABLE, split), ids)
    ok = y >= 0
    return ids[ok], keys[ok], x[ok], y[ok]


def train(
    ds: Path | str,
    cfg: DifficultyConfig | None = None,
    *,
    on_progress: ProgressFn | None = None,
    workers: int = 1,
) -> dict[str, Any]:
    """Train the classifier on the train split's labelled segments (validation: held-out
    vehicle-days of that split), save it to ``DS/models/difficulty.pt`` and return its metrics
    (also ``quality.difficulty``): ``roc_auc``, ``pr_auc``, ``ece``, ``base_rate`` on the
    validation rows, ``n_train``, ``n_val``, and the ``train`` / ``val`` / ``test`` (the test
    split, when labelled) blocks. ``on_progress(epoch, max_epochs)`` after each epoch; features
    are computed by ``workers`` processes."""
    cfg = cfg or DifficultyConfig()
    ds, manifest = _dataset(ds)
    if LABELS_TABLE not in manifest.get("tables", {}):
        raise NotFoundError(f"{ds} has no difficulty labels; run bcsac difficulty label {ds} first")
    inputs = inputs_record(manifest, FEATURE_TABLES + (LABELS_TABLE,))
    config = {
        **cfg.stage_config("train"),
        "model_format": model_format(),
        "feature_names": list(FEATURE_NAMES),
    }
    entry = _stage_entry(config, inputs)
    model_file = ds / MODEL_PATH
    stored = manifest.get("stages", {}).get(STAGE_TRAIN, {})
    if (
        stage.up_to_date(ds, manifest, STAGE_TRAIN, entry)
        and model_file.is_file()
        and sha256_file(model_file) == stored.get("model", {}).get("sha256")
    ):
        log.info("%s difficulty model is up to date; nothing to do", ds)
        return dict(manifest["quality"]["difficulty"])
    _, keys, x, y = _labelled_features(ds, "train", cfg, workers)
    if len(y) == 0:
        raise DataError(f"{ds}: no labelled train segment; run bcsac difficulty label first")
    epochs = (lambda e, _loss: on_progress(e, cfg.max_epochs)) if on_progress else None
    model = train_model(x, y, keys, cfg, FEATURE_NAMES, on_epoch=epochs)
    metrics = _quality(model.metrics, model.model_id)
    if int(manifest["splits"].get("test", {}).get("segments", 0)):
        _, _, x_test, y_test = _labelled_features(ds, "test", cfg, workers)
        if len(y_test):
            metrics["test"] = binary_metrics(y_test, score_segments(model, x_test))
    model.metrics = metrics
    sha = save_model(model_file, model)
    entry["model"] = {"path": MODEL_PATH, "sha256": sha, "model_id": model.model_id}
    stage.update_manifest(ds, STAGE_TRAIN, entry, {"difficulty": metrics})
    log.info("difficulty model %s: validation ROC-AUC %s", model.model_id, metrics["roc_auc"])
    return metrics


def _quality(record: dict[str, Any], model_id: str) -> dict[str, Any]:
    val = record["val"]
    return {
        "model_id": model_id,
        "roc_auc": val["roc_auc"],
        "pr_auc": val["pr_auc"],
        "ece": val["ece"],
        "base_rate": val["base_rate"],
        **{
            k: record[k]
            for k in (
                "n_train",
                "n_val",
                "val_vehicle_days",
                "epochs",
                "best_epoch",
                "val_loss",
                "pos_weight",
            )
        },
        "train": record["train"],
        "val": val,
    }


# ----------------------------------------------------------------------------- score


def score(
    ds: Path | str,
    model_path: Path | str | None = None,
    *,
    on_progress: ProgressFn | None = None,
    workers: int = 1,
) -> dict[str, Any]:
    """Score every segment of both splits with a trained model (default ``DS/models/
    difficulty.pt``; any dataset can be scored with any model) and write the ``difficulty``
    table. Returns ``{"up_to_date", "model_id", "rows": {split: n}}``. Features are computed
    by ``workers`` processes, ingest shard by shard; ``on_progress(done, total)`` counts
    shards."""
    ds, manifest = _dataset(ds)
    _require(manifest, ds, "agents", "bcsac ingest")
    path = Path(model_path) if model_path is not None else ds / MODEL_PATH
    model = load_model(path)
    check_feature_names(model, FEATURE_NAMES)
    feature_cfg = feature_config(model.config)
    config = {"model_id": model.model_id, "features": feature_cfg.stage_config("features")}
    entry = _stage_entry(config, inputs_record(manifest, FEATURE_TABLES))
    if stage.up_to_date(ds, manifest, STAGE_SCORE, entry, (SCORES_TABLE,)):
        log.info("%s difficulty scores are up to date; nothing to do", ds)
        return {
            "up_to_date": True,
            "model_id": model.model_id,
            "rows": manifest["tables"][SCORES_TABLE]["rows"],
        }
    per_split = {}
    for split in _splits(manifest):
        ids, _, x = cached_features(ds, split, feature_cfg, workers, on_progress)
        per_split[split] = pa.Table.from_arrays(
            [
                pa.array(ids, pa.string()),
                pa.array(score_segments(model, x), pa.float32()),
                pa.array(np.full(len(ids), model.model_id, dtype=object), pa.string()),
            ],
            schema=DIFFICULTY_SCHEMA,
        )
    publish_table(ds, SCORES_TABLE, DIFFICULTY_SCHEMA, per_split, STAGE_SCORE, entry)
    return {
        "up_to_date": False,
        "model_id": model.model_id,
        "rows": {s: t.num_rows for s, t in per_split.items()},
    }


def _offset_progress(on_progress: ProgressFn | None, base: int, total: int) -> ProgressFn | None:
    """``on_progress`` for one part of a run: reports ``base + done`` of ``total``."""
    if on_progress is None:
        return None
    return lambda done, _: on_progress(base + done, total)


# ----------------------------------------------------------------------------- bucket


def _scores(ds: Path, manifest: dict[str, Any], splits: list[str]) -> dict[str, pa.Table]:
    _require(manifest, ds, SCORES_TABLE, f"bcsac difficulty score {ds}")
    return {s: read_table(ds, SCORES_TABLE, s) for s in splits}


def _reference(
    ds: Path, scores: dict[str, pa.Table], reference: Path | str | None
) -> tuple[np.ndarray, dict[str, Any]]:
    """Reference scores and their record: ``ds``'s own train split, or every split of another
    scored dataset."""
    if reference is None:
        ref = scores.get("train")
        if ref is None or ref.num_rows == 0:
            raise DataError(f"{ds} has no scored train segments to take percentiles of")
        return ref["score"].to_numpy(), {"reference": "train"}
    ref_ds, ref_manifest = _dataset(reference)
    ref_scores = _scores(ref_ds, ref_manifest, _splits(ref_manifest))
    table = pa.concat_tables(ref_scores.values())
    if table.num_rows == 0:
        raise DataError(f"reference {ref_ds} has no scored segments")
    models = set(table["model"].to_pylist()) | {
        m for t in scores.values() for m in t["model"].to_pylist()
    }
    if len(models) > 1:
        raise DataError(
            f"{ds} and the reference {ref_ds} were scored by different models "
            f"({', '.join(sorted(models))}); score both with one model"
        )
    record = {
        "reference": str(ref_ds.resolve()),
        "reference_inputs": inputs_record(ref_manifest, (SCORES_TABLE,))["sha256"],
    }
    return table["score"].to_numpy(), record


def bucket(
    ds: Path | str,
    tops: tuple[float, ...] = DEFAULT_TOPS,
    reference: Path | str | None = None,
) -> list[dict[str, Any]]:
    """Top-N % buckets of both splits by the score percentiles of a reference set (default: the
    dataset's own train split; or every scored segment of the dataset ``reference``); writes the
    long-format ``buckets`` table and ``DS/plots/buckets.png``; returns the summary rows of
    :func:`bcsac.difficulty.buckets.bucket_summary` (also ``quality.buckets``)."""
    ds, manifest = _dataset(ds)
    splits = _splits(manifest)
    scores = _scores(ds, manifest, splits)
    ref, record = _reference(ds, scores, reference)
    thr = thresholds(ref, tops)
    config = {"tops": sorted(float(t) for t in thr), **record}
    entry = _stage_entry(config, inputs_record(manifest, (SCORES_TABLE,)))
    fresh = stage.up_to_date(ds, manifest, STAGE_BUCKET, entry, (BUCKETS_TABLE,))
    if fresh and (ds / PLOT_PATH).is_file():
        log.info("%s buckets are up to date; nothing to do", ds)
        return list(manifest["quality"]["buckets"]["summary"])
    per_split = {
        s: bucket_table(
            t["segment_id"].to_numpy(zero_copy_only=False), t["score"].to_numpy(), ref, tops
        )
        for s, t in scores.items()
    }
    labels = (
        {s: read_table(ds, LABELS_TABLE, s) for s in splits}
        if LABELS_TABLE in manifest["tables"]
        else {}
    )
    summary = bucket_summary(per_split, labels, splits, [bucket_name(t) for t in thr] + [ALL])
    _save_plot(ds, ref, thr, scores, labels)
    quality = {
        "buckets": {
            **record,
            "thresholds": {f"{t:g}": v for t, v in thr.items()},
            "summary": summary,
        }
    }
    publish_table(ds, BUCKETS_TABLE, BUCKETS_SCHEMA, per_split, STAGE_BUCKET, entry, quality)
    return summary


def _save_plot(
    ds: Path,
    ref: np.ndarray,
    thr: dict[float, float],
    scores: dict[str, pa.Table],
    labels: dict[str, pa.Table],
) -> None:
    per_split = {}
    for split, t in scores.items():
        ids = t["segment_id"].to_numpy(zero_copy_only=False)
        s = t["score"].to_numpy()
        lab = label_array(labels[split], ids) if split in labels else np.full(len(ids), -1)
        per_split[split] = SplitScores(s, percentile_of(s, ref), lab)
    fig = plot_buckets(ref, thr, per_split)
    write_atomic(ds / PLOT_PATH, lambda f: fig.savefig(f, format="png", dpi=100))


__all__ = [
    "BUCKETS_TABLE",
    "LABELS_TABLE",
    "MODEL_PATH",
    "PLOT_PATH",
    "SCORES_TABLE",
    "bucket",
    "inputs_record",
    "label",
    "publish_table",
    "score",
    "train",
]
