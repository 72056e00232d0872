"""Traffic realism: the careful ego, density near it, pedestrians, parked cars, hazards."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from bcsac.schema import AgentType, MapFeatureType, RawLog
from bcsac.synth import HAZARD_KINDS, SynthConfig, build_world, generate_log_with_events
from bcsac.synth.world import road_distance

from .conftest import CLEAN
from .geometry_checks import (
    box_corners,
    boxes_overlap,
    edge_segments,
    frame_view,
    signed_edge_distance,
)


def _ego_contacts(log: RawLog) -> np.ndarray:
    """(N,) bool over observations: the box overlaps the ego's box at the same time."""
    v = frame_view(log)
    ego = np.flatnonzero(v["ego"])
    at = {int(t): i for t, i in zip(v["t"][ego], ego, strict=True)}
    others = np.flatnonzero(~v["ego"])
    e = np.array([at[int(t)] for t in v["t"][others]])
    a = box_corners(v["x"][e], v["y"][e], v["h"][e], v["length"][e], v["width"][e])
    b = box_corners(
        v["x"][others], v["y"][others], v["h"][others], v["length"][others], v["width"][others]
    )
    hit = np.zeros(len(v["t"]), bool)
    hit[others] = boxes_overlap(a, b)
    return hit


def test_careful_ego_never_collides_nor_leaves_the_road(clean_logs: list) -> None:
    for log, events in clean_logs:
        assert events == []
        assert not _ego_contacts(log).any(), log.log_id
        v = frame_view(log)
        ego = v["ego"]
        corners = box_corners(
            v["x"][ego], v["y"][ego], v["h"][ego], v["length"][ego], v["width"][ego]
        ).reshape(-1, 2)
        a, b = edge_segments(log.map)
        assert signed_edge_distance(corners, a, b).min() > 0.5, log.log_id
        speed = np.hypot(v["vx"][ego], v["vy"][ego])
        assert speed.max() < 14.0 and speed.mean() > 3.0
        accel = np.diff(speed) / np.diff(v["t"][ego] / 1e9)
        assert accel.min() > -4.0 and accel.max() < 2.5


def test_no_vehicle_overlaps_without_hazards(clean_logs: list) -> None:
    for log, _ in clean_logs:
        v = frame_view(log)
        cars = np.flatnonzero(v["type"] != AgentType.PEDESTRIAN)
        order = cars[np.argsort(v["t"][cars], kind="stable")]
        t = v["t"][order]
        cuts = np.flatnonzero(np.r_[True, t[1:] != t[:-1], True])
        pairs = []
        for lo, hi in zip(cuts[:-1], cuts[1:], strict=True):
            idx = order[lo:hi]
            i, j = np.triu_indices(len(idx), 1)
            close = np.hypot(v["x"][idx[i]] - v["x"][idx[j]], v["y"][idx[i]] - v["y"][idx[j]]) < 6
            pairs.append(np.stack([idx[i[close]], idx[j[close]]], 1))
        p = np.concatenate(pairs)
        box = [
            box_corners(v["x"][k], v["y"][k], v["h"][k], v["length"][k], v["width"][k])
            for k in (p[:, 0], p[:, 1])
        ]
        assert not boxes_overlap(*box).any(), log.log_id


def test_at_least_64_agents_in_every_10s_window(clean_logs: list) -> None:
    for log, _ in clean_logs:
        tr = log.tracks
        t = (tr.time_ns - tr.time_ns.min()) / 1e9
        windows = [(t >= s) & (t < s + 10.0) for s in range(0, 51, 5)]
        counts = [len(np.unique(tr.track_index[w])) for w in windows]
        assert min(counts) >= 64, counts
        kinds = set(tr.track_type.tolist())
        assert {AgentType.VEHICLE, AgentType.PEDESTRIAN, AgentType.CYCLIST} <= kinds
        # agents appear and disappear
        first = np.array([t[tr.track_index == k].min() for k in range(tr.n_tracks)])
        assert (first > 5.0).sum() > 20


def _in_polygon(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """(n,) bool: points inside a closed convex polygon (any orientation)."""
    edge = np.diff(poly, axis=0)
    rel = points[:, None, :] - poly[None, :-1, :]
    cross = edge[None, :, 0] * rel[..., 1] - edge[None, :, 1] * rel[..., 0]
    return (cross >= 0).all(axis=1) | (cross <= 0).all(axis=1)


def test_pedestrians_on_sidewalks_or_crosswalks(clean_logs: list) -> None:
    world = build_world(CLEAN)
    log = clean_logs[0][0]
    v = frame_view(log)
    ped = v["type"] == AgentType.PEDESTRIAN
    xy = np.stack([v["x"][ped], v["y"][ped]], axis=1)
    on_road = world.on_surface(xy)
    m = log.map
    walks = [
        m.points_xy[m.offsets[f] : m.offsets[f + 1]]
        for f in np.flatnonzero(m.feature_type == MapFeatureType.CROSSWALK)
    ]
    on_walk = np.any([_in_polygon(xy, w) for w in walks], axis=0)
    assert on_walk.sum() > 0
    assert not (on_road & ~on_walk).any()


def test_parked_cars_stay_in_the_parking_strip(clean_logs: list) -> None:
    world = build_world(CLEAN)
    lay = world.layout
    v = frame_view(clean_logs[0][0])
    tr = clean_logs[0][0].tracks
    speed = np.hypot(tr.vx_mps, tr.vy_mps)
    parked = [
        k
        for k in range(tr.n_tracks)
        if tr.track_type[k] == AgentType.VEHICLE
        and speed[tr.track_index == k].max() == 0.0
        and not tr.is_ego[k]
    ]
    assert len(parked) > 20
    first = np.array([np.flatnonzero(tr.track_index == k)[0] for k in parked])
    corners = box_corners(
        v["x"][first], v["y"][first], v["h"][first], v["length"][first], v["width"][first]
    ).reshape(-1, 2)
    own = np.min([road_distance(lay, r, corners) for r in (0, 1, 2)], axis=0)
    lanes_end = lay.n_lanes * lay.lane_w + lay.bike_w
    strip = (own > lanes_end - 0.05) & (own < lay.half_width_m)
    # the rest: cars waiting in a queue for their whole visible run (see test_internals too)
    assert strip.mean() > 0.75


def test_no_designed_hazards_at_zero_rate(clean_logs: list) -> None:
    assert all(events == [] for _, events in clean_logs)


def test_hazards_happen_near_the_ego(hazard_logs: list) -> None:
    events = [e for _, evs in hazard_logs for e in evs]
    assert len(events) >= 6
    assert {e.kind for e in events} <= set(HAZARD_KINDS) and len({e.kind for e in events}) >= 2
    assert all(0.0 <= e.severity <= 1.0 for e in events)
    for log, evs in hazard_logs:
        tr = log.tracks
        ego = tr.track_index == np.flatnonzero(tr.is_ego)[0]
        for e in evs:
            assert tr.time_ns.min() <= e.time_ns <= tr.time_ns.max()
            assert e.track_id in set(tr.track_id.tolist()), e
            actor = tr.track_index == np.flatnonzero(tr.track_id == e.track_id)[0]
            t = tr.time_ns[actor][np.argmin(np.abs(tr.time_ns[actor] - e.time_ns))]
            ax, ay = tr.x_m[actor & (tr.time_ns == t)][0], tr.y_m[actor & (tr.time_ns == t)][0]
            ex, ey = tr.x_m[ego & (tr.time_ns == t)][0], tr.y_m[ego & (tr.time_ns == t)][0]
            assert np.hypot(ax - ex, ay - ey) < 120.0, e


@pytest.mark.parametrize("kind", HAZARD_KINDS)
def test_every_hazard_kind_can_be_staged(kind: str) -> None:
    cfg = dataclasses.replace(CLEAN, hazard_rate_per_min=6.0, hazard_kinds=(kind,))
    log, events = generate_log_with_events(cfg, 1)
    assert events and {e.kind for e in events} == {kind}
    assert all(e.track_id in set(log.tracks.track_id.tolist()) for e in events)


def test_hazards_vary_in_severity(hazard_logs: list) -> None:
    """Severity is long-tailed: mostly mild, sometimes severe; most do not end in contact."""
    sev = np.array([e.severity for _, evs in hazard_logs for e in evs])
    assert np.median(sev) < 0.5 and sev.max() > 0.5
    contacts = [bool(_ego_contacts(log).any()) for log, _ in hazard_logs]
    assert sum(contacts) < len(contacts)


def test_hazard_kinds_are_validated() -> None:
    with pytest.raises(ValueError):
        SynthConfig(hazard_kinds=("meteor",))


def test_density_scales_traffic() -> None:
    cfg = dataclasses.replace(CLEAN, minutes=0.2)
    few = generate_log_with_events(dataclasses.replace(cfg, traffic_density=0.3), 0)[0]
    many = generate_log_with_events(cfg, 0)[0]
    assert few.tracks.n_tracks < 0.6 * many.tracks.n_tracks
    assert isinstance(SynthConfig().traffic_density, float)
