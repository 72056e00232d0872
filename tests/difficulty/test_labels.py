"""Labels: planner outcomes to labels, a user's label file, and merging the two."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from bcsac.difficulty.config import DifficultyConfig
from bcsac.difficulty.labels import (
    import_labels,
    label_array,
    label_segments,
    labels_table,
    merge_labels,
)
from bcsac.schema import LABELS_SCHEMA

IDS = np.array(["b", "a", "c", "d"], dtype=object)
COLLISION = np.array([True, False, False, False])
NEAR_MISS = np.array([True, True, False, False])


def test_planner_flags_decide_the_label() -> None:
    both = labels_table(IDS, COLLISION, NEAR_MISS, DifficultyConfig())
    assert both.schema.equals(LABELS_SCHEMA)
    assert both["segment_id"].to_pylist() == ["a", "b", "c", "d"]
    assert both["label"].to_pylist() == [1, 1, 0, 0]
    assert set(both["source"].to_pylist()) == {"planner:idm"}
    only = labels_table(
        IDS, COLLISION, NEAR_MISS, DifficultyConfig(label_on_near_miss=False, planner="const-vel")
    )
    assert only["label"].to_pylist() == [0, 1, 0, 0]
    assert set(only["source"].to_pylist()) == {"planner:const-vel"}
    with pytest.raises(ValueError, match="both be False"):
        DifficultyConfig(label_on_collision=False, label_on_near_miss=False)
    with pytest.raises(ValueError, match="unknown planner"):
        DifficultyConfig(planner="teleport")


def test_import_parquet_and_csv(tmp_path: Path) -> None:
    pq.write_table(
        pa.table({"segment_id": ["z", "a"], "label": [True, False], "x": [1, 2]}),
        tmp_path / "l.parquet",
    )
    user = import_labels(tmp_path / "l.parquet")
    assert user.schema.equals(LABELS_SCHEMA)
    assert user["segment_id"].to_pylist() == ["a", "z"] and user["label"].to_pylist() == [0, 1]
    assert set(user["source"].to_pylist()) == {"user"} and user["collision"].null_count == 2
    (tmp_path / "l.csv").write_text("label,segment_id\n1,007\n0,b\n")
    csv = import_labels(tmp_path / "l.csv")
    assert csv["segment_id"].to_pylist() == ["007", "b"]  # ids stay strings
    assert csv["label"].to_pylist() == [1, 0]


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("segment_id,hard\na,1\n", "missing column"),
        ("segment_id,label\na,2\n", "0 or 1"),
        ("segment_id,label\na,yes\n", "0/1 or true/false"),
        ("segment_id,label\na,\nb,1\n", "without a label"),
        ("segment_id,label\na,1\na,0\n", "repeat"),
    ],
)
def test_bad_label_files(tmp_path: Path, text: str, message: str) -> None:
    (tmp_path / "l.csv").write_text(text)
    with pytest.raises(ValueError, match=message):
        import_labels(tmp_path / "l.csv")


def test_unreadable_or_missing_file(tmp_path: Path) -> None:
    (tmp_path / "l.parquet").write_text("not parquet")
    with pytest.raises(ValueError, match="readable Parquet"):
        import_labels(tmp_path / "l.parquet")
    with pytest.raises(FileNotFoundError):
        import_labels(tmp_path / "none.csv")


def test_user_labels_win(tmp_path: Path) -> None:
    planner = labels_table(IDS, COLLISION, NEAR_MISS, DifficultyConfig())
    (tmp_path / "l.csv").write_text("segment_id,label\nb,0\ne,1\n")
    merged = merge_labels(planner, import_labels(tmp_path / "l.csv"))
    assert merged["segment_id"].to_pylist() == ["a", "b", "c", "d", "e"]
    assert merged["label"].to_pylist() == [1, 0, 0, 0, 1]
    assert merged["source"].to_pylist()[1] == "user" and merged["source"].to_pylist()[0] != "user"
    assert label_array(merged, np.array(["e", "x", "a"])).tolist() == [1, -1, 1]


def test_label_segments_resimulates_the_split(sim_ds: Path) -> None:
    labels = label_segments(sim_ds, "train", DifficultyConfig(batch_size=3))
    ids = labels["segment_id"].to_pylist()
    assert ids == sorted(ids) and len(ids) == 4
    col = np.array(labels["collision"].to_pylist())
    near = np.array(labels["near_miss"].to_pylist())
    assert (near >= col).all()  # a collision is a near miss
    np.testing.assert_array_equal(labels["label"].to_numpy(), near.astype(np.int8))
    again = label_segments(sim_ds, "train", DifficultyConfig(batch_size=256))
    assert again.equals(labels)  # batching does not change the outcome
