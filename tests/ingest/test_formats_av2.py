"""Argoverse 2 reader: synthetic scenarios built here, and the real sample when it is present."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from bcsac.ingest.errors import RejectedInput
from bcsac.ingest.formats import InputUnit, discover, read_raw_floor, read_unit
from bcsac.schema import DEFAULT_BOX_SIZE_M, AgentType, MapFeatureType, RawLog

SAMPLE_DIR = Path("/work/shared/realdata/av2")
SCENARIO_ID = "0000abcd-0000-4000-8000-000000000001"
START_NS = 315986559459579008.0  # as AV2 stores it: a float
TYPES = {
    "AV": "vehicle", "17": "bus", "18": "motorcyclist", "19": "riderless_bicycle",
    "20": "pedestrian", "21": "cyclist", "22": "static", "23": "unknown",
}  # fmt: skip


def scenario_table(n_steps: int = 3, ego: bool = True, scenario_id: str = SCENARIO_ID) -> pa.Table:
    ids = [t for t in TYPES if ego or t != "AV"]
    track = np.repeat(ids, n_steps)
    step = np.tile(np.arange(n_steps), len(ids))
    n = track.size
    cols: dict[str, Any] = {
        "observed": np.ones(n, bool),
        "track_id": track,
        "object_type": [TYPES[t] for t in track.tolist()],
        "object_category": np.full(n, 2),
        "timestep": step,
        "position_x": step * 1.25 + np.arange(n) * 0.1,
        "position_y": -step * 0.5,
        "heading": np.full(n, 0.3),
        "velocity_x": np.full(n, 12.5),
        "velocity_y": np.full(n, -5.0),
        "scenario_id": [scenario_id] * n,
        "start_timestamp": np.full(n, START_NS),
        "end_timestamp": np.full(n, START_NS + (n_steps - 1) * 1e8),
        "num_timestamps": np.full(n, n_steps),
        "focal_track_id": ["17"] * n,
        "city": ["pittsburgh"] * n,
    }
    return pa.table(cols)


def point(x: float, y: float) -> dict[str, float]:
    return {"x": x, "y": y, "z": 1.0}


def map_doc() -> dict[str, Any]:
    clockwise_open = [point(0, 0), point(0, 10), point(10, 10), point(10, 0)]
    return {
        "lane_segments": {
            "101": {"id": 101, "centerline": [point(0, 5), point(5, 5)], "successors": [102]},
            "102": {
                "id": 102,
                "centerline": [point(5, 5), point(9, 5), point(10, 5)],
                "successors": [],
            },
        },  # fmt: skip
        "drivable_areas": {"201": {"id": 201, "area_boundary": clockwise_open}},
        "pedestrian_crossings": {
            "301": {
                "id": 301,
                "edge1": [point(1, 1), point(1, 3)],
                "edge2": [point(2, 1), point(2, 3)],
            }
        },
    }


def write_av2(
    folder: Path, table: pa.Table | None = None, doc: Any = None, key: str = SCENARIO_ID
) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    scenario = folder / f"scenario_{key}.parquet"
    pq.write_table(scenario_table() if table is None else table, scenario)
    archive = folder / f"log_map_archive_{key}.json"
    archive.write_text(json.dumps(map_doc() if doc is None else doc))
    return [scenario, archive]


def unit(*paths: Path) -> InputUnit:
    return InputUnit("av2", tuple(str(p) for p in paths), sum(p.stat().st_size for p in paths))


def read_one(*paths: Path) -> RawLog:
    (log,) = read_unit(unit(*paths))
    return log


def reason(*paths: Path) -> str:
    with pytest.raises(RejectedInput) as info:
        read_unit(unit(*paths))
    return info.value.reason


# ---------------------------------------------------------------- synthetic


def test_av2_tracks(tmp_path: Path) -> None:
    log = read_one(*write_av2(tmp_path))
    assert (log.log_id, log.vehicle_id, log.day) == (SCENARIO_ID, "av2-pittsburgh", "1980-01-06")
    assert log.source_format == "av2"
    t = log.tracks
    assert t.track_id.tolist() == ["AV", "17", "18", "19", "20", "21", "22", "23"]
    assert t.is_ego.tolist() == [True] + [False] * 7
    v, p, c, o = AgentType.VEHICLE, AgentType.PEDESTRIAN, AgentType.CYCLIST, AgentType.OTHER
    assert t.track_type.tolist() == [v, v, c, o, p, c, o, o]
    expected = [DEFAULT_BOX_SIZE_M[AgentType(k)] for k in t.track_type.tolist()]
    assert t.length_m.tolist() == pytest.approx([e[0] for e in expected])
    assert t.width_m.tolist() == pytest.approx([e[1] for e in expected])
    assert t.size_default.all()
    assert t.n_obs == 24 and t.track_index.tolist() == np.repeat(np.arange(8), 3).tolist()
    assert np.all(np.diff(t.time_ns.reshape(8, 3), axis=1) > 0)
    assert np.all(t.vx_mps == 12.5) and np.all(t.vy_mps == -5.0)


def test_av2_shuffled_rows_read_sorted_by_track_then_time(tmp_path: Path) -> None:
    expected = read_one(*write_av2(tmp_path / "a")).tracks
    table = scenario_table()
    shuffled = table.take(pa.array(np.random.default_rng(4).permutation(table.num_rows)))
    t = read_one(*write_av2(tmp_path / "b", shuffled)).tracks
    assert np.all(np.diff(t.track_index) >= 0)
    assert np.all((np.diff(t.time_ns) > 0) | (np.diff(t.track_index) > 0))
    for name in ("track_id", "track_index", "time_ns", "x_m", "y_m", "heading_rad"):
        assert np.array_equal(getattr(t, name), getattr(expected, name)), name


def test_av2_timestamps_follow_the_official_api(tmp_path: Path) -> None:
    log = read_one(*write_av2(tmp_path))
    official = np.linspace(START_NS, START_NS + 2e8, num=3)  # scenario_serialization.py
    ego = log.tracks.is_ego[log.tracks.track_index]
    assert log.tracks.time_ns[ego].tolist() == np.rint(official).astype(np.int64).tolist()
    assert log.tracks.time_ns[ego].tolist() == [
        315986559459579008, 315986559559579008, 315986559659579008,
    ]  # fmt: skip


def test_av2_positions_keep_full_precision(tmp_path: Path) -> None:
    table = scenario_table()
    log = read_one(*write_av2(tmp_path, table))
    t = log.tracks
    keys = zip(table["track_id"].to_pylist(), table["timestep"].to_pylist(), strict=True)
    x_by_key = dict(zip(keys, table["position_x"].to_pylist(), strict=True))
    steps = np.round((t.time_ns - t.time_ns.min()) / 1e8).astype(int)
    got = {
        (t.track_id[i], s): x
        for i, s, x in zip(t.track_index.tolist(), steps.tolist(), t.x_m.tolist(), strict=True)
    }
    assert got == x_by_key


def test_av2_map(tmp_path: Path) -> None:
    m = read_one(*write_av2(tmp_path)).map
    lane, edge, walk = (
        MapFeatureType.LANE_CENTERLINE,
        MapFeatureType.ROAD_EDGE,
        MapFeatureType.CROSSWALK,
    )
    assert m.feature_id.tolist() == [101, 102, 201, 301]
    assert m.feature_type.tolist() == [lane, lane, edge, walk]
    assert m.offsets.tolist() == [0, 2, 5, 10, 15]
    assert m.successor_offsets.tolist() == [0, 1, 1, 1, 1] and m.successor_ids.tolist() == [102]
    ring = m.points_xy[5:10]
    assert ring.tolist() == [[0, 0], [10, 0], [10, 10], [0, 10], [0, 0]]  # closed, now CCW
    walk_ring = m.points_xy[10:15]
    assert walk_ring.tolist() == [[1, 1], [1, 3], [2, 3], [2, 1], [1, 1]]  # edge1, edge2 reversed


def test_av2_ccw_ring_already_closed_is_kept(tmp_path: Path) -> None:
    doc = map_doc()
    ccw_closed = [point(0, 0), point(4, 0), point(4, 4), point(0, 0)]
    doc["drivable_areas"] = {"9": {"id": 9, "area_boundary": ccw_closed}}
    m = read_one(*write_av2(tmp_path, doc=doc)).map
    assert m.points_xy[5:9].tolist() == [[0, 0], [4, 0], [4, 4], [0, 0]]


def test_av2_without_ego_has_no_ego_track(tmp_path: Path) -> None:
    log = read_one(*write_av2(tmp_path, scenario_table(ego=False)))
    assert not log.tracks.is_ego.any() and log.tracks.n_tracks == 7


def test_av2_floor(tmp_path: Path) -> None:
    assert read_raw_floor(unit(*write_av2(tmp_path))) == 24 + 1


# ---------------------------------------------------------------- rejects


def test_av2_without_map_is_rejected(tmp_path: Path) -> None:
    scenario, archive = write_av2(tmp_path / "a")
    assert reason(scenario) == "Argoverse 2 scenario without its log_map_archive_*.json"
    archive.unlink()
    units, rejects = discover(tmp_path)
    assert units == []
    assert [(r.path, r.reason) for r in rejects] == [
        (
            f"a/scenario_{SCENARIO_ID}.parquet",
            "Argoverse 2 scenario without its log_map_archive_*.json",
        )
    ]


def test_av2_missing_column_is_rejected(tmp_path: Path) -> None:
    paths = write_av2(tmp_path, scenario_table().drop_columns(["heading"]))
    assert reason(*paths) == "Argoverse 2 scenario is missing column(s): heading"


def test_av2_malformed_map_is_rejected(tmp_path: Path) -> None:
    scenario, archive = write_av2(tmp_path)
    archive.write_text('{"lane_segments": {"1": {"id": 1, "centerl')
    assert reason(scenario, archive).startswith("malformed Argoverse 2 log map archive")
    archive.write_text('{"lane_segments": {"1": {"id": 1}}}')
    assert "centerline" in reason(scenario, archive)


# ---------------------------------------------------------------- discover


def test_discover_pairs_av2_files(tmp_path: Path) -> None:
    write_av2(tmp_path / "s1")
    write_av2(tmp_path / "s2", key="other")
    (tmp_path / "s3").mkdir()  # one scenario and one archive of another name: still a pair
    pq.write_table(scenario_table(), tmp_path / "s3" / "scenario_x.parquet")
    (tmp_path / "s3" / "log_map_archive_y.json").write_text(json.dumps(map_doc()))
    (tmp_path / "s4").mkdir()
    (tmp_path / "s4" / "log_map_archive_z.json").write_text(json.dumps(map_doc()))
    pq.write_table(scenario_table(), tmp_path / "s4" / "renamed.parquet")  # sniffed by columns
    (tmp_path / "s5").mkdir()
    (tmp_path / "s5" / "log_map_archive_lonely.json").write_text(json.dumps(map_doc()))
    units, rejects = discover(tmp_path)
    assert [[Path(p).relative_to(tmp_path).as_posix() for p in u.paths] for u in units] == [
        [f"s1/scenario_{SCENARIO_ID}.parquet", f"s1/log_map_archive_{SCENARIO_ID}.json"],
        ["s2/scenario_other.parquet", "s2/log_map_archive_other.json"],
        ["s3/scenario_x.parquet", "s3/log_map_archive_y.json"],
        ["s4/renamed.parquet", "s4/log_map_archive_z.json"],
    ]
    assert {u.format for u in units} == {"av2"}
    assert [(r.path, r.reason) for r in rejects] == [
        (
            "s5/log_map_archive_lonely.json",
            "Argoverse 2 log map archive without its scenario_*.parquet",
        )
    ]
    assert all(len(read_unit(u)) == 1 for u in units)


# ---------------------------------------------------------------- the real sample


@pytest.fixture
def av2_sample() -> InputUnit:
    if not SAMPLE_DIR.is_dir():
        pytest.skip(f"{SAMPLE_DIR} is absent")
    units, rejects = discover(SAMPLE_DIR)
    assert rejects == [] and len(units) == 1 and units[0].format == "av2"
    return units[0]


def test_av2_sample_reads(av2_sample: InputUnit) -> None:
    (log,) = read_unit(av2_sample)
    t = log.tracks
    assert t.is_ego.sum() == 1 and t.track_id[t.is_ego][0] == "AV"
    ego_times = t.time_ns[t.is_ego[t.track_index]]
    assert ego_times.size == 110 and np.unique(ego_times).size == 110
    assert np.all(np.abs(np.diff(ego_times) - 100_000_000) < 1_000)  # 10 Hz
    assert log.vehicle_id.startswith("av2-") and log.log_id in Path(av2_sample.paths[0]).name
    m = log.map
    types = m.feature_type.tolist()
    assert (
        types.count(MapFeatureType.LANE_CENTERLINE) > 0
        and types.count(MapFeatureType.ROAD_EDGE) > 0
    )
    for f in np.flatnonzero(m.feature_type == MapFeatureType.ROAD_EDGE):
        ring = m.points_xy[m.offsets[f] : m.offsets[f + 1]]
        area2 = np.sum(ring[:-1, 0] * ring[1:, 1] - ring[1:, 0] * ring[:-1, 1])
        assert np.array_equal(ring[0], ring[-1]) and area2 > 0
    assert read_raw_floor(av2_sample) == t.n_obs + 1
