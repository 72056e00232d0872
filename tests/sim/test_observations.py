"""Ego-centric observations: frame and scaling, masks and padding, K nearest against brute force,
road points of the ego's cell, lights, the route ahead, the per-scene cache, and the docs."""

from __future__ import annotations

import gc
from pathlib import Path

import numpy as np
import pytest
import torch

from bcsac.schema import AgentType, LightState
from bcsac.sim import observations as obs_mod
from bcsac.sim.build import build_scenes
from bcsac.sim.config import ObservationConfig, SimConfig
from bcsac.sim.observations import (
    AGENT_FEATURES,
    EGO_FEATURES,
    LIGHT_FEATURES,
    ROAD_FEATURES,
    ROUTE_FEATURES,
    Observation,
    Observer,
    ego_cell,
    ego_layout,
    observation_shapes,
    observe,
    observer_for,
)
from bcsac.sim.scene import Scene
from tests.sim.conftest import tiny_arrays

CFG = ObservationConfig(num_road_points=8, num_route_points=16)
ROOT = Path(__file__).resolve().parents[2]


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().numpy().astype(np.float64)


@pytest.fixture(scope="module")
def tiny_scene() -> Scene:
    return build_scenes(tiny_arrays(), None, SimConfig(), obs_cfg=CFG)


def _state(rows: list[list[float]]) -> torch.Tensor:
    return torch.tensor(rows, dtype=torch.float32)


def _local(xy: np.ndarray, ego: np.ndarray) -> np.ndarray:
    """(N, 2) scene positions -> ego frame of one (4,) ego state."""
    c, s = np.cos(ego[2]), np.sin(ego[2])
    r = xy - ego[:2]
    return np.stack([c * r[:, 0] + s * r[:, 1], c * r[:, 1] - s * r[:, 0]], axis=1)


# ----------------------------------------------------------------------------- tiny scene


def test_shapes_and_feature_sizes(tiny_scene: Scene) -> None:
    assert (EGO_FEATURES, AGENT_FEATURES, ROAD_FEATURES, LIGHT_FEATURES, ROUTE_FEATURES) == (
        35,
        12,
        9,
        6,
        2,
    )
    o = observe(tiny_scene, 0, tiny_scene.ego_start, CFG)
    for name, shape in observation_shapes(CFG).items():
        value = getattr(o, name)
        assert tuple(value.shape) == (2, *shape), name
        assert value.dtype == (torch.bool if name.endswith("mask") else torch.float32), name


def test_agent_straight_ahead_for_an_ego_heading_north(tiny_scene: Scene) -> None:
    # segment 0, step 0: agent 1 (a 4 x 1.8 m vehicle, heading 0, 3 m/s along x) is at (12, 1)
    ego = _state([[12.0, -9.0, np.pi / 2, 3.0], [0.0, 0.0, 0.0, 0.0]])
    o = observe(tiny_scene, 0, ego, CFG)
    vehicle = AgentType.VEHICLE
    rows = _np(o.agents[0])[_np(o.agents_mask[0]).astype(bool)]
    car = rows[rows[:, 8 + vehicle] == 1]
    assert len(car) == 1
    x, y, cos, sin, vx, vy, length, width = car[0, :8]
    np.testing.assert_allclose([x, y], [10.0 / CFG.position_scale_m, 0.0], atol=1e-6)
    np.testing.assert_allclose([cos, sin], [0.0, -1.0], atol=1e-6)  # it drives to our right
    # relative velocity (3, 0) - (0, 3) in scene axes = (-3, -3) in the ego frame
    np.testing.assert_allclose([vx, vy], np.array([-3.0, -3.0]) / CFG.speed_scale_mps, atol=1e-6)
    np.testing.assert_allclose([length, width], np.array([4.0, 1.8]) / CFG.size_scale_m, 1e-6)
    np.testing.assert_allclose(_np(o.ego[0, :3]), np.array([3.0 / 20, 4.5 / 5, 1.9 / 5]), 1e-6)


def test_invalid_agents_and_padding_are_masked(tiny_scene: Scene) -> None:
    o = observe(tiny_scene, 4, tiny_scene.ego_log[:, 4], CFG)  # agent 1 of segment 0 is in a gap
    mask = _np(o.agents_mask).astype(bool)
    assert mask.sum(axis=1).tolist() == [1, 1]  # a pedestrian; segment 1's cyclist
    assert _np(o.agents[0, 0, 8 + AgentType.PEDESTRIAN]) == 1
    assert _np(o.agents[1, 0, 8 + AgentType.CYCLIST]) == 1
    assert not _np(o.agents)[~mask].any()  # padded rows are zero
    o = observe(tiny_scene, 6, tiny_scene.ego_log[:, 6], CFG)
    assert _np(o.agents_mask[0]).sum() == 2


def test_road_points_of_the_ego_cell_and_the_cell_ahead(tiny_scene: Scene) -> None:
    ego = _state([[3.0, 2.0, 0.3, 5.0], [1.0, 4.0, -2.0, 1.0]])
    o = observe(tiny_scene, 0, ego, CFG)
    heading = ego[:, 2]
    ahead = ego[:, :2] + CFG.road_lookahead_m * torch.stack([heading.cos(), heading.sin()], -1)
    cells = ego_cell(tiny_scene, ego[:, :2]), ego_cell(tiny_scene, ahead)
    half = CFG.num_road_points // 2
    for b in range(2):
        near = tiny_scene.road_cells[b, cells[0][b], : CFG.num_road_points - half]
        idx = torch.cat([near, tiny_scene.road_cells[b, cells[1][b], :half]])
        ok = _np(idx >= 0).astype(bool)
        np.testing.assert_array_equal(_np(o.road_mask[b]).astype(bool), ok)
        pts = _np(tiny_scene.road_xy[b, idx[ok]])
        e = _np(ego[b])
        np.testing.assert_allclose(_np(o.road[b, ok, :2]), _local(pts, e) / 50.0, atol=1e-6)
        d = _np(tiny_scene.road_dir[b, idx[ok]])
        np.testing.assert_allclose(_np(o.road[b, ok, 2:4]), _local(d, np.r_[0, 0, e[2]]), 1e-5)
        kinds = _np(tiny_scene.road_type[b, idx[ok]]).astype(int)
        np.testing.assert_array_equal(_np(o.road[b, ok, 4:]).argmax(axis=1), kinds)
        assert not _np(o.road[b, ~ok]).any()
    assert _np(o.road_mask[1]).sum() == 8  # segment 1 has 6 road points: 4 of each cell


def test_lights_nearest_with_state_at_the_step(tiny_scene: Scene) -> None:
    ego = _state([[25.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]])
    for t, first in ((2, LightState.RED), (7, LightState.GREEN)):
        o = observe(tiny_scene, t, ego, CFG)
        np.testing.assert_array_equal(_np(o.lights_mask).sum(axis=1), [2, 0])
        np.testing.assert_allclose(_np(o.lights[0, 0, :2]), [5 / 50, 5 / 50], atol=1e-6)
        np.testing.assert_allclose(_np(o.lights[0, 1, :2]), [-35 / 50, -5 / 50], atol=1e-6)
        assert _np(o.lights[0, 0, 2:]).argmax() == first
        assert _np(o.lights[0, 1, 2:]).argmax() == LightState.YELLOW
        assert not _np(o.lights[1]).any() and o.lights.shape[1] == CFG.num_lights


def test_route_points_ahead(tiny_scene: Scene) -> None:
    ego = _state([[5.3, 0.4, 0.0, 5.0], [0.0, 0.0, np.pi / 2, 0.0]])
    o = observe(tiny_scene, 0, ego, CFG)
    route = _np(o.route[0]) * 50.0
    assert _np(o.route_mask[0]).all()
    np.testing.assert_allclose(route[0], [0.7, -0.4], atol=1e-5)  # x = 6: first point ahead
    np.testing.assert_allclose(np.diff(route[:, 0]), 2.0, atol=1e-5)
    # segment 1, heading north: 0, 2, 4 m straight ahead, then the diagonal to the right
    route1, mask1 = _np(o.route[1]) * 50.0, _np(o.route_mask[1]).astype(bool)
    assert mask1.sum() == 5 and not route1[~mask1].any()
    np.testing.assert_allclose(route1[:3], [[0, 0], [2, 0], [4, 0]], atol=1e-5)
    np.testing.assert_allclose(route1[3], [5.6, -1.2], atol=1e-5)
    near_end = observe(tiny_scene, 0, _state([[45.0, 0.0, 0.0, 0.0]] * 2), CFG)
    assert _np(near_end.route_mask[0]).sum() == 3  # 46, 48, 50 m, then the route ends


def test_step_bounds_and_road_width(tiny_scene: Scene) -> None:
    with pytest.raises(IndexError, match="outside 0..10"):
        observe(tiny_scene, 11, tiny_scene.ego_start, CFG)
    with pytest.raises(ValueError, match="num_road_points"):
        observe(tiny_scene, 0, tiny_scene.ego_start, ObservationConfig(num_road_points=9))


def test_observer_is_cached_per_scene_and_dropped_with_it() -> None:
    scene = build_scenes(tiny_arrays(), None, obs_cfg=CFG)
    first = observer_for(scene, CFG)
    assert observer_for(scene, CFG) is first
    key = (id(scene), CFG)
    assert key in obs_mod._OBSERVERS
    direct = Observer(scene, CFG)(3, scene.ego_log[:, 3])
    cached = observe(scene, 3, scene.ego_log[:, 3], CFG)
    for name in observation_shapes(CFG):
        assert torch.equal(getattr(direct, name), getattr(cached, name))
    del scene, first
    gc.collect()
    assert key not in obs_mod._OBSERVERS


# ----------------------------------------------------------------------------- synthetic scenes


def _reference_agents(scene: Scene, t: int, ego: np.ndarray, k: int) -> list[np.ndarray]:
    """Per scene, the features of its k nearest valid agents, by brute force in numpy."""
    out = []
    for b in range(scene.batch_size):
        ok = _np(scene.agent_valid[b, :, t]).astype(bool)
        xy = _np(scene.agent_xy[b, :, t])[ok]
        order = np.argsort(np.linalg.norm(xy - ego[b, :2], axis=1), kind="stable")[:k]
        local = _local(xy, ego[b])[order] / 50.0
        rel_h = _np(scene.agent_heading[b, :, t])[ok][order] - ego[b, 2]
        ego_v = ego[b, 3] * np.array([np.cos(ego[b, 2]), np.sin(ego[b, 2])])
        vel = _local(_np(scene.agent_vel[b, :, t])[ok][order] - ego_v, np.r_[0, 0, ego[b, 2]])
        size = _np(scene.agent_size[b])[ok][order] / 5.0
        kind = np.eye(4)[_np(scene.agent_type[b]).astype(int)[ok][order]]
        out.append(
            np.concatenate(
                [local, np.cos(rel_h)[:, None], np.sin(rel_h)[:, None], vel / 20.0, size, kind], 1
            )
        )
    return out


@pytest.mark.parametrize("t", [0, 37, 150])
def test_k_nearest_agents_match_brute_force(train_scene: Scene, t: int) -> None:
    cfg = ObservationConfig(num_agents=5)
    gen = torch.Generator().manual_seed(t)
    ego = train_scene.ego_log[:, t] + torch.randn(train_scene.batch_size, 4, generator=gen)
    o = observe(train_scene, t, ego, cfg)
    ref = _reference_agents(train_scene, t, _np(ego), cfg.num_agents)
    for b, r in enumerate(ref):
        mask = _np(o.agents_mask[b]).astype(bool)
        assert mask.sum() == len(r) and mask[: len(r)].all()
        got = _np(o.agents[b, : len(r)])
        dist = np.hypot(got[:, 0], got[:, 1])
        np.testing.assert_allclose(dist, np.hypot(r[:, 0], r[:, 1]), atol=2e-6)  # the nearest
        np.testing.assert_allclose(got, r, atol=2e-5)


def test_route_ahead_on_synthetic_logs(train_scene: Scene) -> None:
    spacing = SimConfig().route_spacing_m
    for t in (0, 75, 140):
        o = observe(train_scene, t, train_scene.ego_log[:, t])
        route = _np(o.route) * 50.0
        mask = _np(o.route_mask).astype(bool)
        assert mask[:, 0].all()
        assert (route[:, 0, 0] > -0.05).all()  # at or past the ego's projection
        assert (np.hypot(route[:, 0, 0], route[:, 0, 1]) < spacing + 0.5).all()  # near the ego
        chord = np.linalg.norm(np.diff(route, axis=1), axis=2)[mask[:, 1:]]
        assert chord.max() < spacing + 1e-3 and np.median(chord) > spacing - 0.01  # arc spacing
        assert (np.diff(route[:, :, 0], axis=1)[mask[:, 1:]] > 0).mean() > 0.95  # forward


def test_lights_and_road_on_synthetic_logs(train_scene: Scene) -> None:
    o = observe(train_scene, 20, train_scene.ego_log[:, 20])
    assert isinstance(o, Observation)
    assert _np(o.lights_mask).sum(axis=1).min() >= 1 and _np(o.road_mask).all()
    d = np.hypot(_np(o.lights[..., 0]), _np(o.lights[..., 1]))
    d[~_np(o.lights_mask).astype(bool)] = np.inf
    assert (np.diff(d, axis=1)[np.isfinite(d[:, 1:])] >= -1e-6).all()  # nearest first
    onehot = _np(o.lights[..., 2:])[_np(o.lights_mask).astype(bool)]
    np.testing.assert_allclose(onehot.sum(axis=1), 1.0)
    dist_m = np.hypot(_np(o.road[..., 0]), _np(o.road[..., 1])) * 50
    assert (dist_m < 45).all()  # around the ego and the cell 25 m ahead
    ahead = _np(o.road[:, ObservationConfig().num_road_points // 2 :, 0]) * 50
    assert np.median(ahead) > 10  # the second half lies ahead


def test_scene_without_traffic_lights_observes(train_scene: Scene) -> None:
    """A scene with no light at all (L = 0) still gives an observation (bug: it crashed)."""
    from dataclasses import replace

    empty = replace(
        train_scene,
        light_xy=train_scene.light_xy[:, :0],
        light_state=train_scene.light_state[:, :0],
        light_valid=train_scene.light_valid[:, :0],
    )
    obs = observe(empty, 3, empty.ego_start)
    assert obs.lights.shape[1] == ObservationConfig().num_lights and not obs.lights_mask.any()


# ----------------------------------------------------------------------------- the ego token (v2)


def _ego_groups(o: Observation, cfg: ObservationConfig) -> dict[str, np.ndarray]:
    return {k: _np(o.ego[:, v]) for k, v in ego_layout(cfg).items()}


def test_ego_token_route_lead_and_history_by_hand(tiny_scene: Scene) -> None:
    """Segment 0: ego at (5.3, 0.4) heading +x at 5 m/s; the route runs along y = 0; agent 1
    (4 x 1.8 m, 3 m/s) is at (12, 1); a pedestrian at (8, -6) is outside the corridor."""
    ego = _state([[5.3, 0.4, 0.0, 5.0], [0.0, 0.0, np.pi / 2, 0.0]])
    g = _ego_groups(observe(tiny_scene, 0, ego, CFG), CFG)
    assert g["base"].shape[1] + g["history"].shape[1] + g["route"].shape[1] == 3 + 9 + 9
    np.testing.assert_allclose(g["route"][0, :3], [0.4 / 5, 1.0, 0.0], atol=1e-6)
    # the route 10 / 25 / 50 m on from the projection (s = 5.3): route points at s = 16, 32, 50
    probes = np.array([[10.7, -0.4], [26.7, -0.4], [44.7, -0.4]]) / 50
    np.testing.assert_allclose(g["route"][0, 3:], probes.ravel(), atol=1e-5)
    # lead: gap 6.7 - (4.5 + 4) / 2 m, its speed 3 m/s, closing at 2 m/s
    np.testing.assert_allclose(g["lead"][0], [1.0, 2.45 / 50, 3.0 / 20, 2.0 / 20], atol=1e-6)
    np.testing.assert_allclose(g["follower"][0], [0.0, 60 / 50, 0.0, 0.0], atol=1e-6)  # none
    # from 20 m further on, agent 1 is the follower: 13.3 m behind, 2 m/s slower (opening)
    behind = _ego_groups(observe(tiny_scene, 0, _state([[25.3, 0.4, 0.0, 5.0]] * 2), CFG), CFG)
    np.testing.assert_allclose(behind["follower"][0], [1.0, 9.05 / 50, 0.15, -0.1], atol=1e-6)
    # constant-speed backfill: 0.5, 1, 1.5 s ago the ego was 2.5, 5, 7.5 m behind, at 5 m/s
    hist = np.array([[-0.25, 0.0, 0.25], [-0.5, 0.0, 0.25], [-0.75, 0.0, 0.25]])
    np.testing.assert_allclose(g["history"][0], hist.ravel(), atol=1e-6)
    # no light on the route (light 0 is 5 m beside it, light 1 behind): the horizon, no state
    np.testing.assert_allclose(g["light"][0], [0.0, 60 / 50, 0, 0, 0, 0], atol=1e-6)


def test_light_on_the_route_with_its_distance_and_state(tiny_scene: Scene) -> None:
    from dataclasses import replace

    moved = tiny_scene.light_xy.clone()
    moved[0, 0] = torch.tensor([30.0, 0.5])  # onto the route, 30 m along it
    scene = replace(tiny_scene, light_xy=moved)
    ego = _state([[5.3, 0.4, 0.0, 5.0], [0.0, 0.0, np.pi / 2, 0.0]])
    for t, state in ((2, LightState.RED), (7, LightState.GREEN)):
        light = _ego_groups(observe(scene, t, ego, CFG), CFG)["light"]
        expected = np.r_[1.0, 24.7 / 50, np.eye(4)[state]]
        np.testing.assert_allclose(light[0], expected, atol=1e-5)
    beyond = _ego_groups(observe(scene, 2, _state([[31.0, 0.0, 0.0, 5.0]] * 2), CFG), CFG)
    assert beyond["light"][0, 0] == 0  # passed it


def test_history_is_the_simulated_past_in_the_current_frame(tiny_scene: Scene) -> None:
    from bcsac.sim.env import Simulator

    sim = Simulator(tiny_scene, obs_cfg=CFG)
    sim.reset()
    states = [sim.ego.clone()]
    for t in range(8):
        steer = 0.3 if t % 2 else -0.1
        sim.step(torch.tensor([[steer, -1.0], [0.2, 1.0]]), with_obs=False)
        states.append(sim.ego.clone())
    hist = _ego_groups(sim.observe(), CFG)["history"].reshape(2, 3, 3)
    now = _np(states[-1])
    for b in range(2):
        for k, back in enumerate((5, 10, 15)):
            past = _np(states[8 - back][b]) if back <= 8 else None
            if past is None:  # before step 0: constant-speed backfill from the start
                start = _np(states[0][b])
                dist = start[3] * (back - 8) * 0.1
                past = start - np.r_[dist * np.cos(start[2]), dist * np.sin(start[2]), 0, 0]
            np.testing.assert_allclose(hist[b, k, :2], _local(past[None, :2], now[b])[0] / 10, 1e-5)
            np.testing.assert_allclose(hist[b, k, 2], past[3] / 20, atol=1e-6)


def test_lead_matches_brute_force_on_synthetic_logs(train_scene: Scene) -> None:
    cfg = ObservationConfig(num_agents=train_scene.agent_xy.shape[1])  # every agent is observed
    for t, side in ((10, 1.0), (80, 1.0), (10, -1.0), (80, -1.0)):
        ego = train_scene.ego_log[:, t]
        group = "lead" if side > 0 else "follower"
        lead = _ego_groups(observe(train_scene, t, ego, cfg), cfg)[group]
        e = _np(ego)
        for b in range(train_scene.batch_size):
            ok = _np(train_scene.agent_valid[b, :, t]).astype(bool)
            rel = _local(_np(train_scene.agent_xy[b, :, t])[ok], e[b]) * np.array([side, 1.0])
            size = _np(train_scene.agent_size[b])[ok]
            corridor = (rel[:, 0] > 0) & (np.abs(rel[:, 1]) < 1.5 + size[:, 1] / 2)
            gap = np.maximum(rel[:, 0] - (_np(train_scene.ego_size[b, 0]) + size[:, 0]) / 2, 0)
            gap = np.where(corridor, gap, np.inf)
            if gap.min() >= 60:
                np.testing.assert_allclose(lead[b, :2], [0.0, 1.2], atol=1e-6)
                continue
            i = gap.argmin()
            v = _np(train_scene.agent_vel[b, :, t])[ok][i]
            speed = v[0] * np.cos(e[b, 2]) + v[1] * np.sin(e[b, 2])
            np.testing.assert_allclose(lead[b, :3], [1.0, gap[i] / 50, speed / 20], atol=2e-5)
