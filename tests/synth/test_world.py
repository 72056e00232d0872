"""The road network: lanes, road edges, crosswalks, traffic lights."""

from __future__ import annotations

import numpy as np
import pytest

from bcsac.schema import LightState, MapFeatureType, RawLog
from bcsac.synth import build_world

from .conftest import CLEAN
from .geometry_checks import edge_segments, signed_edge_distance


@pytest.fixture(scope="module")
def log(clean_logs: list) -> RawLog:
    return clean_logs[0][0]


def _features(log: RawLog, kind: MapFeatureType) -> list[np.ndarray]:
    m = log.map
    picked = np.flatnonzero(m.feature_type == kind)
    return [m.points_xy[m.offsets[f] : m.offsets[f + 1]] for f in picked]


def test_lanes_connect_and_run_with_traffic(log: RawLog) -> None:
    m = log.map
    lanes = np.flatnonzero(m.feature_type == MapFeatureType.LANE_CENTERLINE)
    by_id = {int(m.feature_id[f]): f for f in range(m.n_features)}
    assert len(set(m.feature_id.tolist())) == m.n_features
    for f in lanes:
        pts = m.points_xy[m.offsets[f] : m.offsets[f + 1]]
        assert len(pts) >= 2 and np.linalg.norm(np.diff(pts, axis=0), axis=1).max() < 1.5
        for succ in m.successor_ids[m.successor_offsets[f] : m.successor_offsets[f + 1]]:
            g = by_id[int(succ)]
            assert m.feature_type[g] == MapFeatureType.LANE_CENTERLINE
            assert np.linalg.norm(m.points_xy[m.offsets[g]] - pts[-1]) < 1e-6
    # vehicles drive along the direction of the nearest lane
    tr = log.tracks
    moving = np.flatnonzero(np.hypot(tr.vx_mps, tr.vy_mps) > 3.0)[::50]
    pts = np.concatenate([m.points_xy[m.offsets[f] : m.offsets[f + 1] - 1] for f in lanes])
    dirs = np.concatenate(
        [np.diff(m.points_xy[m.offsets[f] : m.offsets[f + 1]], axis=0) for f in lanes]
    )
    for i in moving:
        j = np.argmin(np.hypot(pts[:, 0] - tr.x_m[i], pts[:, 1] - tr.y_m[i]))
        if np.hypot(pts[j, 0] - tr.x_m[i], pts[j, 1] - tr.y_m[i]) < 1.0:
            v = np.array([tr.vx_mps[i], tr.vy_mps[i]])
            cos = dirs[j] @ v / (np.linalg.norm(dirs[j]) * np.linalg.norm(v))
            assert cos > -0.5  # never against the lane it drives on (crossing lanes: cos ~ 0)


def test_two_lanes_per_direction() -> None:
    world = build_world(CLEAN)
    assert world.layout.n_lanes >= 2
    assert len(world.inter_xy) == 5  # ring crossed by two straight roads


def test_road_edges_have_the_road_on_their_left(log: RawLog) -> None:
    world = build_world(CLEAN)
    for pts in _features(log, MapFeatureType.ROAD_EDGE):
        seg = np.diff(pts, axis=0)
        length = np.linalg.norm(seg, axis=1)
        mid = 0.5 * (pts[1:] + pts[:-1])
        left = np.stack([-seg[:, 1], seg[:, 0]], 1) / length[:, None]
        from_ends = np.minimum(np.cumsum(length), length.sum() - np.cumsum(length) + length)
        inner = from_ends > 1.5
        assert world.on_surface(mid[inner] + 0.3 * left[inner]).all()
        assert not world.on_surface(mid[inner] - 0.3 * left[inner]).any()
    a, b = edge_segments(log.map)
    lanes = np.concatenate(_features(log, MapFeatureType.LANE_CENTERLINE))[::7]
    assert (signed_edge_distance(lanes, a, b) > 1.0).all()


def test_crosswalks_at_every_intersection(log: RawLog) -> None:
    world = build_world(CLEAN)
    walks = _features(log, MapFeatureType.CROSSWALK)
    assert len(walks) == 4 * len(world.inter_xy)
    centres = np.array([w[:-1].mean(axis=0) for w in walks])
    for xy in world.inter_xy:
        assert (np.linalg.norm(centres - xy, axis=1) < 30.0).sum() == 4
    for w in walks:
        assert np.allclose(w[0], w[-1])
    assert len(_features(log, MapFeatureType.STOP_LINE)) == 4 * len(world.inter_xy)


def test_lights_per_incoming_lane_cycle_consistently(log: RawLog) -> None:
    world = build_world(CLEAN)
    lights, m = log.lights, log.map
    n_heads = len(world.ap_cw) * world.layout.n_lanes
    assert len(lights.light_id) == n_heads == 5 * 4 * 2
    times = np.unique(log.tracks.time_ns)
    assert len(lights.time_ns) == n_heads * len(times)
    assert np.array_equal(np.unique(lights.time_ns), times)
    by_id = {int(m.feature_id[f]): f for f in range(m.n_features)}
    for head, lane in enumerate(lights.lane_id):
        f = by_id[int(lane)]
        assert m.feature_type[f] == MapFeatureType.LANE_CENTERLINE
        assert np.linalg.norm(m.points_xy[m.offsets[f + 1] - 1] - lights.light_xy[head]) < 1e-6
    order = np.lexsort((lights.time_ns, lights.light_index))
    states = lights.state[order].reshape(n_heads, len(times))
    allowed = {(3, 3), (3, 2), (2, 2), (2, 1), (1, 1), (1, 3)}
    for row in states:
        assert {(int(a), int(b)) for a, b in zip(row[:-1], row[1:], strict=True)} <= allowed
    assert {LightState.GREEN, LightState.YELLOW, LightState.RED} <= set(states.ravel().tolist())
    # the two phases of an intersection are never both non-red
    ap = np.repeat(np.arange(len(world.ap_cw)), world.layout.n_lanes)
    for inter in range(len(world.inter_xy)):
        go = states != LightState.RED
        major = go[(world.ap_inter[ap] == inter) & (world.ap_phase[ap] == 0)].any(axis=0)
        minor = go[(world.ap_inter[ap] == inter) & (world.ap_phase[ap] == 1)].any(axis=0)
        assert not (major & minor).any()
