"""Resampling, windowing, agent selection, map clipping and routes on hand-built logs."""

from __future__ import annotations

import numpy as np

from bcsac.ingest.config import IngestConfig
from bcsac.ingest.mapclip import clip_map
from bcsac.ingest.resample import grid_offsets_ns, resample_tracks
from bcsac.ingest.segment import cut_windows
from bcsac.ingest.tables import segment_log
from bcsac.schema import RawMap
from tests.logs import make_log


def test_grid_offsets_are_rounded_multiples_of_dt() -> None:
    g = grid_offsets_ns(10_000_000_000, 15.0)
    assert g.shape == (151,)
    assert g[1] == 66_666_667 and g[-1] == 10_000_000_000


def test_linear_motion_is_resampled_exactly() -> None:
    log = make_log(rate_hz=10.0, duration_s=12.0, n_agents=2)
    res = resample_tracks(log.tracks, 15.0, 0.5)
    ego = res.track == 0
    t = res.grid_offset_ns[res.step[ego]] / 1e9
    np.testing.assert_allclose(res.x_m[ego], 10.0 * t, atol=1e-9)
    np.testing.assert_allclose(res.vx_mps[ego], 10.0)


def test_gap_longer_than_max_gap_is_not_filled() -> None:
    log = make_log(rate_hz=10.0, duration_s=30.0, n_agents=0)
    t = log.tracks
    keep = ~((t.time_ns - t.time_ns.min() > 12e9) & (t.time_ns - t.time_ns.min() < 13e9))
    gappy = type(t)(
        **{
            k: (getattr(t, k)[keep] if getattr(t, k).shape[0] == t.n_obs else getattr(t, k))
            for k in t.__dataclass_fields__
        }
    )
    res = resample_tracks(gappy, 15.0, 0.5)
    times = res.grid_offset_ns[res.step] / 1e9
    assert not ((times > 12.0) & (times < 13.0)).any()
    valid = np.zeros(res.num_steps, bool)
    valid[res.step] = True
    win = cut_windows(valid, 151, 150)
    # windows never straddle the gap: each lies before 12 s or after 13 s
    starts = res.grid_offset_ns[win.start_step] / 1e9
    ends = res.grid_offset_ns[win.start_step + 150] / 1e9
    assert ((ends <= 12.0) | (starts >= 13.0)).all()


def test_heading_interpolates_across_wraparound() -> None:
    log = make_log(rate_hz=10.0, duration_s=12.0, n_agents=0)
    t = log.tracks
    n = t.n_obs
    heading = np.where(np.arange(n) % 2 == 0, np.pi - 0.01, -np.pi + 0.01)
    wrapped = type(t)(
        **{**{k: getattr(t, k) for k in t.__dataclass_fields__}, "heading_rad": heading}
    )
    res = resample_tracks(wrapped, 15.0, 0.5)
    # every interpolated heading stays within 0.011 rad of +-pi, never near 0
    assert (np.abs(np.abs(res.heading_rad) - np.pi) < 0.011).all()


def test_windows_back_to_back_share_one_state() -> None:
    win = cut_windows(np.ones(451, bool), 151, 150)
    np.testing.assert_array_equal(win.start_step, [0, 150, 300])


def test_agents_sorted_nearest_first_and_capped() -> None:
    log = make_log(n_agents=6)
    cfg = IngestConfig(max_agents=3)
    segs = segment_log(log, cfg)
    agents = segs.tables["agents"].to_pydict()
    first = [
        tid
        for sid, tid in zip(agents["segment_id"], agents["track_id"], strict=True)
        if sid.endswith("_000000")
    ]
    assert first == ["ego", "a0", "a1", "a2"]


def test_map_clipped_to_radius_and_split_at_cuts() -> None:
    log = make_log(n_agents=0)
    path = np.stack([np.linspace(0, 100, 151), np.zeros(151)], axis=1)[None]
    lines = clip_map(log.map, path, 30.0)
    xs = lines.points_xy[:, 0]
    # within radius plus one vertex past each cut (vertex spacing 2 m)
    assert xs.min() >= -30.0 - 2.1 and xs.max() <= 130.0 + 2.1
    # lane 1 starts at x = 150 m, beyond the disc; lane 0 and the edge are kept
    assert set(lines.feature.tolist()) == {0, 2}


def test_polyline_leaving_and_reentering_is_split() -> None:
    from bcsac.schema import RawMap

    x = np.linspace(-20.0, 120.0, 71)
    y = np.where((x > 30.0) & (x < 70.0), 80.0, 5.0)  # detours far away in the middle
    raw = RawMap(
        feature_id=np.array([1]),
        feature_type=np.array([2], np.int8),
        offsets=np.array([0, 71]),
        points_xy=np.stack([x, y], 1),
        successor_offsets=np.array([0, 0]),
        successor_ids=np.zeros(0, np.int64),
    )
    path = np.stack([np.linspace(0, 100, 151), np.zeros(151)], axis=1)[None]
    lines = clip_map(raw, path, 30.0)
    assert lines.segment.tolist() == [0, 0]
    assert lines.feature.tolist() == [0, 0]


def test_route_extends_past_the_ego_path_along_successors() -> None:
    log = make_log(n_agents=0, duration_s=12.0)
    segs = segment_log(log, IngestConfig(route_extension_m=60.0))
    route_x = np.array(segs.tables["segments"]["route_x_m"][0].as_py())
    ego_end = 100.0
    assert route_x[150] == np.float64(route_x[150])
    assert ego_end + 55.0 < route_x[-1] <= ego_end + 61.0


def _raw_map(*polylines: list[list[float]]) -> RawMap:
    pts = [np.asarray(p, dtype=float) for p in polylines]
    n = len(pts)
    return RawMap(
        feature_id=np.arange(n) + 1,
        feature_type=np.full(n, 2, np.int8),
        offsets=np.concatenate([[0], np.cumsum([len(p) for p in pts])]),
        points_xy=np.concatenate(pts),
        successor_offsets=np.zeros(n + 1, np.int64),
        successor_ids=np.zeros(0, np.int64),
    )


def test_long_edges_passing_the_path_are_kept() -> None:
    path = np.stack([np.linspace(0, 100, 151), np.zeros(151)], axis=1)[None]
    raw = _raw_map([[-300, 5], [400, 5]], [[50, -120], [50, 120]], [[50, 1]])
    lines = clip_map(raw, path, 100.0)
    # both two-vertex lines cross the disc though no vertex is inside it; a lone vertex is dropped
    assert lines.feature.tolist() == [0, 1]
    assert np.diff(lines.offsets).tolist() == [2, 2]


def test_reentering_polyline_with_few_outside_vertices_is_split() -> None:
    path = np.stack([np.linspace(0, 100, 151), np.zeros(151)], axis=1)[None]
    raw = _raw_map([[0, 10], [50, 10], [50, 400], [60, 400], [60, 10], [100, 10]])
    lines = clip_map(raw, path, 100.0)
    assert lines.offsets.tolist() == [0, 3, 6]
    np.testing.assert_array_equal(lines.points_xy[:3], [[0, 10], [50, 10], [50, 400]])


def test_grid_never_passes_the_ego_span() -> None:
    assert grid_offsets_ns(9_999_999_999, 15.0).shape == (150,)
    assert grid_offsets_ns(10_000_000_000, 15.0).shape == (151,)


def test_log_a_nanosecond_short_of_10s_is_rejected_not_lost() -> None:
    import dataclasses

    import pytest

    from bcsac.ingest.errors import RejectedInput
    from bcsac.ingest.validate import validate_raw_log
    from bcsac.schema import RawTracks

    log = make_log(duration_s=10.0, n_agents=0)
    t = log.tracks
    time_ns = t.time_ns.copy()
    time_ns[time_ns == time_ns.max()] -= 1
    fields = {k: getattr(t, k) for k in t.__dataclass_fields__}
    short = dataclasses.replace(log, tracks=RawTracks(**{**fields, "time_ns": time_ns}))
    with pytest.raises(RejectedInput, match="s long"):
        validate_raw_log(short, IngestConfig())
    assert segment_log(log, IngestConfig()).num_segments == 1


def test_route_has_no_repeated_vertex_at_lane_junctions() -> None:
    import dataclasses

    log = make_log(n_agents=0, duration_s=12.0)
    a = np.stack([np.linspace(-50.0, 150.0, 101), np.zeros(101)], axis=1)
    b = np.stack([np.linspace(150.0, 400.0, 126), np.zeros(126)], axis=1)  # starts on a's end
    lanes = RawMap(
        feature_id=np.array([7, 8]),
        feature_type=np.array([1, 1], np.int8),
        offsets=np.array([0, 101, 227]),
        points_xy=np.concatenate([a, b]),
        successor_offsets=np.array([0, 1, 1]),
        successor_ids=np.array([8]),
    )
    segs = segment_log(dataclasses.replace(log, map=lanes), IngestConfig(route_extension_m=100.0))
    x = np.array(segs.tables["segments"]["route_x_m"][0].as_py())
    y = np.array(segs.tables["segments"]["route_y_m"][0].as_py())
    steps = np.hypot(np.diff(x[150:]), np.diff(y[150:]))
    assert x[-1] > 190.0 and (steps > 0).all()


def test_lights_without_observations_do_not_crash() -> None:
    from bcsac.ingest.mapclip import segment_lights
    from bcsac.schema import RawLights

    empty = RawLights.empty()
    lights = RawLights(
        light_id=np.array([5]),
        light_xy=np.array([[10.0, 0.0]]),
        lane_id=np.array([-1]),
        light_index=empty.light_index,
        time_ns=empty.time_ns,
        state=empty.state,
    )
    paths = np.zeros((2, 151, 2))
    seg, light, state = segment_lights(lights, paths, np.zeros((2, 151), np.int64), 100.0, 0.5)
    assert seg.size == 0 and state.shape == (0, 151)
