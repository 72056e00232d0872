"""Features on hand-built scenes with known geometry, and the Parquet reader against the numpy
dataset API."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from bcsac.datasets import load_segments
from bcsac.difficulty.config import DifficultyConfig
from bcsac.difficulty.feature_io import iter_logged_scenes, scenes_from_arrays, segment_features
from bcsac.difficulty.features import (
    FEATURE_NAMES,
    FEATURES,
    LoggedScenes,
    aligned_box_gap_m,
    compute_features,
    thin_route,
    time_to_collision_s,
)
from bcsac.ingest.config import IngestConfig
from bcsac.ingest.pipeline import ingest
from bcsac.schema import AgentType

K = 16
DT = 0.1
CFG = DifficultyConfig(time_stride=1)


def _scene(agents: list[dict], ego_mps: float = 10.0) -> LoggedScenes:
    """One segment of K steps: the ego (4 x 2 m) drives +x at ``ego_mps`` from the origin; each
    agent dict gives x0, y0, vx, vy (m, m/s), type, size and optionally valid (K,); the route is
    the ego's path then 45 m more along +x, a point every metre."""
    t = np.arange(K) * DT
    a1 = 1 + len(agents)
    xy = np.zeros((1, a1, K, 2), np.float32)
    vel = np.zeros((1, a1, K, 2), np.float32)
    heading = np.zeros((1, a1, K), np.float32)
    valid = np.zeros((1, a1, K), bool)
    kind = np.zeros((1, a1), np.int8)
    size = np.zeros((1, a1, 2), np.float32)
    xy[0, 0, :, 0], vel[0, 0, :, 0], valid[0, 0] = ego_mps * t, ego_mps, True
    kind[0, 0], size[0, 0] = AgentType.VEHICLE, (4, 2)
    for i, a in enumerate(agents, start=1):
        xy[0, i, :, 0] = a["x0"] + a["vx"] * t
        xy[0, i, :, 1] = a["y0"] + a["vy"] * t
        vel[0, i, :] = (a["vx"], a["vy"])
        heading[0, i] = np.arctan2(a["vy"], a["vx"]) if (a["vx"] or a["vy"]) else 0.0
        valid[0, i] = a.get("valid", True)
        kind[0, i], size[0, i] = a["type"], a["size"]
    route_x = np.r_[ego_mps * t, ego_mps * t[-1] + np.arange(1.0, 46.0)]
    route = np.stack([route_x, np.zeros_like(route_x)], axis=-1)[None].astype(np.float32)
    return LoggedScenes(
        segment_id=np.array(["s"]),
        xy_m=xy,
        heading_rad=heading,
        vel_mps=vel,
        valid=valid,
        agent_type=kind,
        size_m=size,
        route_xy_m=route,
        route_valid=np.ones(route.shape[:2], bool),
        dt_s=DT,
        steps=np.arange(K),
        num_steps=K,
    )


def _features(agents: list[dict], ego_mps: float = 10.0) -> dict[str, float]:
    x = compute_features(_scene(agents, ego_mps), CFG)
    assert x.shape == (1, len(FEATURE_NAMES)) and x.dtype == np.float32
    return dict(zip(FEATURE_NAMES, x[0].tolist(), strict=True))


PARKED_AHEAD = {
    "x0": 30.0,
    "y0": 0.0,
    "vx": 0.0,
    "vy": 0.0,
    "type": AgentType.VEHICLE,
    "size": (4, 2),
}
FOLLOWER = {
    "x0": -10.0,
    "y0": 0.0,
    "vx": 12.0,
    "vy": 0.0,
    "type": AgentType.VEHICLE,
    "size": (4, 2),
}
PEDESTRIAN = {
    "x0": 12.0,
    "y0": 3.0,
    "vx": 0.0,
    "vy": -8.0,
    "type": AgentType.PEDESTRIAN,
    "size": (0.6, 0.6),
}
GHOST = {**PARKED_AHEAD, "x0": 5.0, "valid": False}


def test_every_feature_is_documented_with_a_unit() -> None:
    units = ("_mps", "_mps2", "_radps", "_m", "_s")
    for name, text in FEATURES:
        assert text
        assert name.endswith(units) or name.startswith(("agents_", "pedestrians_", "cyclists_"))
    doc = (Path(__file__).resolve().parents[2] / "docs" / "difficulty.md").read_text()
    missing = [n for n in FEATURE_NAMES if f"`{n}`" not in doc]
    assert not missing, f"docs/difficulty.md does not list {missing}"


def test_ego_kinematics() -> None:
    f = _features([])
    assert f["ego_speed_mean_mps"] == pytest.approx(10.0)
    assert f["ego_speed_min_mps"] == pytest.approx(10.0)
    assert f["ego_accel_max_abs_mps2"] == pytest.approx(0.0, abs=1e-4)
    assert f["ego_stopped_s"] == 0.0 and f["ego_yaw_rate_max_abs_radps"] == 0.0


def test_without_agents_every_interaction_is_capped() -> None:
    f = _features([GHOST])  # an agent slot that is never valid
    assert f["gap_min_m"] == CFG.gap_cap_m and f["ttc_min_s"] == CFG.ttc_cap_s
    assert f["agents_valid"] == 0 and f["agents_within_10m"] == 0 and f["agents_on_route"] == 0
    assert f["pet_min_s"] == CFG.ttc_cap_s and f["route_gap_min_m"] == 5.0


def test_a_car_closing_in_ahead_gives_a_small_gap_and_ttc() -> None:
    f = _features([PARKED_AHEAD])
    # the ego's front reaches x = 17 at the last step, 1.5 s; the car's rear is at 28
    assert f["gap_min_m"] == pytest.approx(11.0, abs=1e-4)
    assert f["gap_ahead_min_m"] == pytest.approx(11.0, abs=1e-4)
    assert f["ttc_ahead_min_s"] == pytest.approx(1.1, abs=1e-4)  # 11 m at 10 m/s
    assert f["ttc_min_s"] == pytest.approx(1.1, abs=1e-4)
    assert f["closing_speed_at_closest_mps"] == pytest.approx(10.0, abs=1e-4)
    assert f["agents_within_2m"] == 0 and f["agents_within_10m"] == 0  # never below 11 m
    assert f["agents_on_route"] == 1 and f["agents_on_extension"] == 1  # parked past the path end
    assert f["agents_crossing_route"] == 0 and f["agents_crossing_ahead"] == 0
    assert f["route_gap_min_m"] == pytest.approx(-2.0)  # on the route line: minus both half widths


def test_closer_is_harder() -> None:
    near = _features([{**PARKED_AHEAD, "x0": 22.0}])
    far = _features([PARKED_AHEAD])
    assert near["gap_min_m"] < far["gap_min_m"] and near["ttc_min_s"] < far["ttc_min_s"]
    assert near["agents_within_5m"] == 1 and far["agents_within_5m"] == 0


def test_a_follower_closing_from_behind() -> None:
    f = _features([FOLLOWER])
    assert f["gap_behind_min_m"] == pytest.approx(3.0, abs=1e-4)  # 6 m closing at 2 m/s for 1.5 s
    assert f["ttc_behind_min_s"] == pytest.approx(1.5, abs=1e-4)
    assert f["gap_ahead_min_m"] == CFG.gap_cap_m and f["agents_on_route"] == 0


def test_a_pedestrian_crossing_in_front() -> None:
    f = _features([PEDESTRIAN])
    assert f["agents_crossing_ahead"] == 1 and f["pedestrians_within_10m"] == 1
    assert f["cyclists_within_10m"] == 0 and f["agents_crossing_route"] == 1
    # within 1 m of the route from 0.1 to 0.66 s (at x = 12); the ego gets there at 1.2 s
    assert f["pet_min_s"] == pytest.approx(0.6) and f["pet_crossing_min_s"] == f["pet_min_s"]
    assert f["agents_cutting_in"] == 0


def test_waiting_for_crossing_traffic() -> None:
    crossing = {
        "x0": 10.0,
        "y0": 8.0,
        "vx": 0.0,
        "vy": -10.0,
        "type": AgentType.VEHICLE,
        "size": (4, 2),
    }
    free = _features([crossing], ego_mps=0.0)
    assert free["ego_stopped_s"] == pytest.approx(1.6) and free["ego_speed_max_mps"] == 0.0
    assert free["ego_stopped_no_lead_s"] == pytest.approx(1.6)  # nothing ahead to wait for
    assert free["agents_crossing_route"] == 1 and free["agents_crossing_unshielded"] == 1
    assert free["agents_on_route_while_stopped"] == 1 and free["agents_on_extension"] == 1
    lead = {**PARKED_AHEAD, "x0": 6.0}  # a car waiting between the ego and the crossing
    shielded = _features([crossing, lead], ego_mps=0.0)
    assert shielded["ego_stopped_no_lead_s"] == 0.0
    assert shielded["agents_crossing_route"] == 1 and shielded["agents_crossing_unshielded"] == 0


def test_box_gap_and_ttc_by_hand() -> None:
    sizes = np.array([[[4.0, 2.0], [4.0, 2.0]]], np.float32)  # (S=1, A1=2, 2)
    lon = np.array([[[10.0, 0.0, 5.0, 3.0]]])
    lat = np.array([[[0.0, 5.0, 4.0, 0.0]]])
    rel = np.array([[[0.0, 0.0, 0.0, np.pi / 2]]])
    gap = aligned_box_gap_m(lon, lat, rel, sizes)[0, 0]
    # ahead: 10 - 4; beside: 5 - 2; diagonal: hypot(1, 2); crosswise overlap: max(3 - 3, 0 - 2)
    np.testing.assert_allclose(gap, [6.0, 3.0, np.hypot(1.0, 2.0), 0.0], atol=1e-6)
    ttc = time_to_collision_s(
        np.array([6.0, 6.0, -1.0, np.inf]), np.array([2.0, -1.0, 3.0, 5.0]), 10.0
    )
    np.testing.assert_allclose(ttc, [3.0, 10.0, 0.0, 10.0])


def test_thin_route_merges_a_stop() -> None:
    x = np.r_[0.0, 0.5, 1.2, 1.2, 1.2, 2.5, 4.0]
    route = np.stack([x, np.zeros_like(x)], -1)[None]
    thin = thin_route(route, np.ones((1, 7), bool), 1.0)
    assert thin.first[0, thin.valid[0]].tolist() == [0, 2, 5, 6]
    assert thin.last[0, thin.valid[0]].tolist() == [1, 4, 5, 6]
    np.testing.assert_allclose(thin.tangent[0, thin.valid[0]], [[1, 0]] * 4)


def test_chunks_padding_and_sampling(monkeypatch: pytest.MonkeyPatch) -> None:
    scenes = _scene([PARKED_AHEAD, FOLLOWER, PEDESTRIAN])
    whole = compute_features(scenes, CFG)
    monkeypatch.setattr("bcsac.difficulty.features.CHUNK_ELEMENTS", 7)
    np.testing.assert_array_equal(compute_features(scenes, CFG), whole)
    three = DifficultyConfig(time_stride=3)
    sampled = scenes.every(3)
    assert sampled.steps.tolist() == [0, 3, 6, 9, 12, 15]
    assert sampled.sample_dt_s == pytest.approx(0.3)
    assert sampled.every(3) is sampled  # already sampled: no copy
    np.testing.assert_array_equal(compute_features(scenes, three), compute_features(sampled, three))


@pytest.fixture(scope="module")
def split_files_ds(sim_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The simulator fixture's logs ingested with at most 40 rows per part file, so segments
    continue from one agents file into the next."""
    out = tmp_path_factory.mktemp("features") / "DS"
    ingest(sim_root / "logs", out, IngestConfig(max_agents=16, max_rows_per_file=40))
    return out


@pytest.mark.parametrize("split", ["train", "test"])
def test_reader_matches_the_dataset_api(split_files_ds: Path, split: str) -> None:
    chunks = list(iter_logged_scenes(split_files_ds, split, stride=5))
    assert len(chunks) > 1 or split == "test"  # the files really split the train segments
    ids, keys, x = segment_features(split_files_ds, split)
    arrays = load_segments(split_files_ds, split)
    np.testing.assert_array_equal(ids, arrays.segment_id)
    np.testing.assert_array_equal(x, compute_features(scenes_from_arrays(arrays)))
    assert all("|2026-" in k for k in keys)


def test_reader_needs_a_dataset(tmp_path: Path, split_files_ds: Path) -> None:
    with pytest.raises(FileNotFoundError):
        segment_features(tmp_path, "train")
    copy = tmp_path / "DS"
    shutil.copytree(split_files_ds, copy)
    (copy / "manifest.json").write_text(
        (copy / "manifest.json").read_text().replace('"agents"', '"agents_gone"')
    )
    with pytest.raises(FileNotFoundError, match="agents"):
        segment_features(copy, "train")
