"""`validate_dataset` finds leakage and NaNs; `dataset_info` counts; load_segments shapes."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from bcsac.datasets import load_segments, read_manifest
from bcsac.datasets.inspect import dataset_info, validate_dataset
from bcsac.datasets.io import sha256_file
from bcsac.ingest.pipeline import ingest
from bcsac.schema import AGENTS_SCHEMA
from tests.logs import write_mcap_logs


@pytest.fixture
def ds(tmp_path: Path) -> Path:
    src = write_mcap_logs(tmp_path / "in", 4, duration_s=21.0, file_prefix="")
    ingest(src, tmp_path / "ds")
    return tmp_path / "ds"


def _register(ds: Path, table: str, split: str, path: Path) -> None:
    manifest = read_manifest(ds)
    rel = path.relative_to(ds).as_posix()
    files = [f for f in manifest["tables"][table]["files"] if f["path"] != rel]
    files.append(
        {
            "path": rel,
            "split": split,
            "rows": pq.read_metadata(path).num_rows,
            "bytes": path.stat().st_size,
            "sha256": sha256_file(path),
        }
    )
    manifest["tables"][table]["files"] = files
    (ds / "manifest.json").write_text(json.dumps(manifest))


def test_sound_dataset_validates(ds: Path) -> None:
    assert validate_dataset(ds) == []


def test_vehicle_day_in_both_splits_is_reported(ds: Path) -> None:
    train = next((ds / "segments" / "split=train").glob("*.parquet"))
    leak = ds / "segments" / "split=test" / "part-99999-000.parquet"
    leak.parent.mkdir(exist_ok=True)
    shutil.copy(train, leak)
    _register(ds, "segments", "test", leak)
    assert any("in both splits" in p for p in validate_dataset(ds))


def test_nan_at_a_valid_step_is_reported(ds: Path) -> None:
    part = next((ds / "agents" / "split=train").glob("*.parquet"))
    t = pq.read_table(part)
    x = t["x_m"].combine_chunks()
    flat = x.values.to_numpy().copy()
    flat[3] = np.nan
    bad = pa.ListArray.from_arrays(x.offsets, pa.array(flat))
    pq.write_table(
        t.set_column(t.schema.get_field_index("x_m"), AGENTS_SCHEMA.field("x_m"), bad), part
    )
    _register(ds, "agents", "train", part)
    assert any("NaN" in p for p in validate_dataset(ds))


def test_info_counts_match_the_manifest(ds: Path) -> None:
    info = dataset_info(ds)
    manifest = read_manifest(ds)
    for split in ("train", "test"):
        assert info["splits"][split]["segments"] == manifest["splits"][split]["segments"]
    assert info["splits"]["train"]["segments"] + info["splits"]["test"]["segments"] == 8
    assert info["splits"]["train"]["agents_max"] == 5


def test_load_segments_shapes_and_masks(ds: Path) -> None:
    seg = load_segments(ds, "train")
    s = seg.num_segments
    assert seg.x_m.shape == (s, 65, 151) and seg.valid[:, 0].all()
    assert seg.valid[:, 1:6].all() and not seg.valid[:, 6:].any()
    assert (seg.track_id[:, 0] == "ego").all()
    assert seg.route_xy.shape[0] == s and seg.route_valid[:, :151].all()
    assert seg.map_valid.any()
    ego_from_parquet = pq.read_table(next((ds / "agents" / "split=train").glob("*.parquet")))
    first = ego_from_parquet.filter(pc.equal(ego_from_parquet["agent_index"], 0)).sort_by(
        "segment_id"
    )
    np.testing.assert_array_equal(seg.x_m[0, 0], np.asarray(first["x_m"][0].as_py()))


def test_repeated_segment_ids_are_reported_and_refused(ds: Path) -> None:
    train = next((ds / "segments" / "split=train").glob("*.parquet"))
    twin = train.with_name("part-99999-000.parquet")
    shutil.copy(train, twin)
    _register(ds, "segments", "train", twin)
    assert any("repeat" in p for p in validate_dataset(ds))
    with pytest.raises(ValueError, match="repeats segment ids"):
        load_segments(ds, "train")
