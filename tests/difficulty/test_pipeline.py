"""The difficulty stages on dataset folders: one end-to-end run on a hazard-rich synthetic dataset
(label with IDM, train, score, bucket) and the stage contracts on the small simulator dataset."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.compute as pc
import pytest

from bcsac.datasets.api import read_table
from bcsac.datasets.inspect import validate_dataset
from bcsac.difficulty import pipeline as stages
from bcsac.difficulty.config import DifficultyConfig
from bcsac.difficulty.evaluate import roc_auc
from bcsac.difficulty.feature_io import segment_features, segment_keys
from bcsac.difficulty.features import FEATURE_NAMES
from bcsac.difficulty.labels import label_array
from bcsac.difficulty.model import load_model, save_model, validation_mask
from bcsac.ingest.config import IngestConfig
from bcsac.ingest.pipeline import ingest
from bcsac.sim.selection import bucket_members
from bcsac.synth import SynthConfig
from tests.difficulty.corpus import write_corpus_parallel

HAZARD_SYNTH = SynthConfig(
    seed=1,
    num_logs=64,
    minutes=1.0,
    hazard_rate_per_min=8.0,
    num_vehicles=8,
    num_days=8,
    internal_rate_hz=15.0,
)
"""64 one-minute logs, one per vehicle-day, with 8 designed hazards per minute (the internal
simulation at 15 Hz to halve its cost)."""
HAZARD_INGEST = IngestConfig(max_agents=32, test_fraction=0.4)
"""About 190 train and 130 test segments."""


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The hazard-rich dataset after label, train, score and bucket, with what they returned."""
    root = tmp_path_factory.mktemp("difficulty")
    write_corpus_parallel(root / "logs", HAZARD_SYNTH)
    ingest(root / "logs", root / "DS", HAZARD_INGEST)
    ds = root / "DS"
    out: dict[str, Any] = {"ds": ds, "label": stages.label(ds)}
    out["train"] = stages.train(ds)
    out["score"] = stages.score(ds)
    out["bucket"] = stages.bucket(ds)
    return out


def test_stages_add_their_tables_and_the_dataset_validates(run: dict[str, Any]) -> None:
    ds = run["ds"]
    manifest = json.loads((ds / "manifest.json").read_text())
    for table, stage in (
        ("difficulty_labels", "difficulty_label"),
        ("difficulty", "difficulty_score"),
        ("buckets", "bucket"),
        ("difficulty_features", "difficulty_features"),
    ):
        assert manifest["tables"][table]["stage"] == stage
        assert set(manifest["stages"][stage]) >= {"config", "config_hash", "inputs"}
    assert manifest["stages"]["difficulty_train"]["model"]["path"] == "models/difficulty.pt"
    assert (ds / "models" / "difficulty.pt").is_file() and (ds / "plots" / "buckets.png").is_file()
    quality = manifest["quality"]["difficulty"]
    assert set(quality) >= {"roc_auc", "pr_auc", "ece", "base_rate", "n_train", "n_val", "test"}
    assert validate_dataset(ds) == []
    segments = manifest["splits"]
    for split in ("train", "test"):
        assert manifest["tables"]["difficulty"]["rows"][split] == segments[split]["segments"]
        labels = read_table(ds, "difficulty_labels", split)
        assert labels.num_rows == segments[split]["segments"]
        assert run["label"]["splits"][split]["positives"] == int(pc.sum(labels["label"]).as_py())


def _held_out(ds: Path) -> tuple[np.ndarray, np.ndarray]:
    """Labels and scores of every segment on a vehicle-day the model never trained on: the test
    split and the validation vehicle-days of the train split."""
    cfg = DifficultyConfig()
    ids, keys = segment_keys(ds, "train")
    held = validation_mask(keys, cfg.val_fraction, cfg.val_salt)
    y, p = [], []
    for split, rows in (("train", ids[held]), ("test", None)):
        scores = read_table(ds, "difficulty", split).sort_by("segment_id")
        sid = scores["segment_id"].to_numpy(zero_copy_only=False).astype(str)
        keep = np.isin(sid, rows) if rows is not None else np.ones(len(sid), bool)
        y.append(label_array(read_table(ds, "difficulty_labels", split), sid[keep]))
        p.append(scores["score"].to_numpy()[keep])
    return np.concatenate(y), np.concatenate(p)


def test_difficulty_is_learned_on_held_out_vehicle_days(run: dict[str, Any]) -> None:
    """A small version of the acceptance (docs/difficulty.md). Measured with this fixture (seed 1)
    and the default labels (collision or a near miss under 0.3 m): test ROC-AUC 0.817, all held-out
    rows 0.851, Top10 label rate 3.0x (test) and 6.7x (train) the overall rate."""
    test = run["train"]["test"]
    assert test["n"] >= 100 and test["positives"] >= 15
    assert test["roc_auc"] >= 0.70
    y, p = _held_out(run["ds"])
    assert len(y) > test["n"] and roc_auc(y, p) >= 0.72
    rows = {(r["split"], r["bucket"]): r for r in run["bucket"]}
    for split in ("train", "test"):
        assert rows[(split, "top10")]["rate_vs_all"] >= 2.0
        assert rows[(split, "all")]["segments"] == rows[(split, "all")]["labelled"]


def test_buckets_are_long_format_and_the_simulator_reads_them(run: dict[str, Any]) -> None:
    ds = run["ds"]
    table = read_table(ds, "buckets", "train")
    names = table["bucket"].to_pylist()
    ids = table["segment_id"].to_pylist()
    top10 = sorted(i for i, b in zip(ids, names, strict=True) if b == "top10")
    assert bucket_members(ds, "train", "top10") == top10
    n_train = names.count("all")
    assert abs(len(top10) - 0.1 * n_train) <= 1  # the reference is the train split itself
    assert set(top10) <= {i for i, b in zip(ids, names, strict=True) if b == "top50"}


def test_two_feature_workers_give_the_same_features(run: dict[str, Any]) -> None:
    one = segment_features(run["ds"], "test")
    two = segment_features(run["ds"], "test", workers=2)
    for a, b in zip(one, two, strict=True):
        np.testing.assert_array_equal(a, b)


def test_the_features_table_caches_what_the_logs_give(run: dict[str, Any]) -> None:
    ds = run["ds"]
    manifest = json.loads((ds / "manifest.json").read_text())
    entry = manifest["stages"]["difficulty_features"]
    assert entry["config"]["feature_names"] == list(FEATURE_NAMES)
    assert manifest["tables"]["difficulty_features"]["stage"] == "difficulty_features"
    for split in ("train", "test"):
        ids, keys, x = stages.cached_features(ds, split, DifficultyConfig())
        fresh = segment_features(ds, split)
        np.testing.assert_array_equal(ids, fresh[0])
        np.testing.assert_array_equal(keys, fresh[1])
        np.testing.assert_array_equal(x, fresh[2])


def test_other_feature_settings_recompute_the_cache(small_ds: Path) -> None:
    first = stages.features(small_ds)
    assert not first["up_to_date"] and first["rows"] == {"train": 4, "test": 2}
    assert stages.features(small_ds)["up_to_date"]
    strided = DifficultyConfig(time_stride=3)
    assert not stages.features(small_ds, strided)["up_to_date"]
    _, _, x = stages.cached_features(small_ds, "train", strided)
    np.testing.assert_array_equal(x, segment_features(small_ds, "train", strided)[2])
    assert validate_dataset(small_ds) == []


def test_rerun_is_a_no_op(run: dict[str, Any]) -> None:
    ds = run["ds"]
    manifest = (ds / "manifest.json").read_bytes()
    files = {p: p.stat().st_mtime_ns for p in ds.rglob("*") if p.is_file()}
    assert stages.label(ds)["up_to_date"]
    assert stages.train(ds) == run["train"]
    assert stages.score(ds)["up_to_date"]
    assert stages.bucket(ds) == run["bucket"]
    assert (ds / "manifest.json").read_bytes() == manifest
    assert {p: p.stat().st_mtime_ns for p in ds.rglob("*") if p.is_file()} == files


@pytest.fixture
def small_ds(sim_ds: Path, tmp_path: Path) -> Path:
    """A writable copy of the session's small simulator dataset (4 train, 2 test segments)."""
    shutil.copytree(sim_ds, tmp_path / "DS")
    return tmp_path / "DS"


def test_a_dataset_the_model_never_saw(run: dict[str, Any], small_ds: Path) -> None:
    model = run["ds"] / "models" / "difficulty.pt"
    with pytest.raises(FileNotFoundError, match="difficulty label"):
        stages.train(small_ds)  # no labels yet
    with pytest.raises(FileNotFoundError, match="difficulty score"):
        stages.bucket(small_ds)  # no scores yet
    scored = stages.score(small_ds, model)
    assert scored["rows"] == {"train": 4, "test": 2} and not scored["up_to_date"]
    rows = stages.bucket(small_ds, tops=(5,), reference=run["ds"])
    assert [r["bucket"] for r in rows if r["split"] == "train"] == ["top5", "all"]
    assert rows[0]["labelled"] == 0  # no labels: counts only
    assert validate_dataset(small_ds) == []
    entry = json.loads((small_ds / "manifest.json").read_text())["stages"]["bucket"]
    assert entry["config"]["reference"] == str(run["ds"].resolve())


def test_a_model_of_an_older_format_is_retrained(
    run: dict[str, Any], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A model file this bcsac would refuse to read is never taken as up to date (before the
    fix, train reported the old model and score then failed with "retrain it")."""
    ds = tmp_path / "DS"
    shutil.copytree(run["ds"], ds)
    monkeypatch.setattr("bcsac.difficulty.model.TRANSFORM", "a-newer-transform")
    with pytest.raises(ValueError, match="retrain"):
        load_model(ds / "models" / "difficulty.pt")
    stages.train(ds)
    assert load_model(ds / "models" / "difficulty.pt").feature_names == FEATURE_NAMES
    assert sum(stages.score(ds)["rows"].values()) > 0


def test_a_model_with_other_features_is_refused(run: dict[str, Any], small_ds: Path) -> None:
    model = load_model(run["ds"] / "models" / "difficulty.pt")
    model.feature_names = model.feature_names[:-1] + ("something_else_m",)
    save_model(small_ds / "old.pt", model)
    with pytest.raises(ValueError, match="other features"):
        stages.score(small_ds, small_ds / "old.pt")


def test_imported_labels_win_and_config_changes_relabel(small_ds: Path, tmp_path: Path) -> None:
    first = stages.label(small_ds)
    ids = read_table(small_ds, "difficulty_labels", "train")["segment_id"].to_pylist()
    planner = read_table(small_ds, "difficulty_labels", "train")["label"].to_pylist()
    csv = tmp_path / "mine.csv"
    csv.write_text(f"segment_id,label\n{ids[0]},{1 - planner[0]}\nnot-in-ds,1\n")
    merged = stages.label(small_ds, import_path=csv)
    table = read_table(small_ds, "difficulty_labels", "train")
    assert table["label"].to_pylist()[0] == 1 - planner[0]
    assert table["source"].to_pylist()[0] == "user"
    assert merged["splits"]["train"]["user_labels"] == 1
    assert stages.label(small_ds, import_path=csv)["up_to_date"]
    relabel = stages.label(small_ds, DifficultyConfig(label_on_near_miss=False))
    assert not relabel["up_to_date"] and relabel["splits"]["train"]["user_labels"] == 0
    assert first["splits"]["train"]["segments"] == 4
    none = tmp_path / "none.csv"
    none.write_text("segment_id,label\nnot-in-ds,1\n")
    with pytest.raises(ValueError, match="none of the"):
        stages.label(small_ds, import_path=none)
    assert validate_dataset(small_ds) == []
    np.testing.assert_array_equal(
        read_table(small_ds, "difficulty_labels", "test")["segment_id"].to_numpy(),
        np.sort(read_table(small_ds, "segments", "test")["segment_id"].to_numpy()),
    )
