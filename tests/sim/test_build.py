"""Scene building: local frame, ego start and actions, map tensors, route resampling, the spatial
index against brute force, and loading scenes from a dataset."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
import torch

from bcsac.datasets import load_segments
from bcsac.datasets.api import SegmentArrays
from bcsac.errors import RequestError
from bcsac.schema import MapFeatureType
from bcsac.sim import spatial as spatial_module
from bcsac.sim.build import build_scenes, resample_route, select_segments
from bcsac.sim.config import ObservationConfig, SimConfig
from bcsac.sim.load import iter_scene_batches, load_scenes, read_ego_actions
from bcsac.sim.scene import Scene
from bcsac.sim.spatial import point_segment_distance, segment_box_distance
from tests.sim.conftest import TINY_ORIGIN, TINY_ROUTES, TINY_STEPS, tiny_arrays

SMALL_OBS = ObservationConfig(num_road_points=8)


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().numpy()


@pytest.fixture(scope="module")
def tiny_scene() -> Scene:
    return build_scenes(tiny_arrays(), None, SimConfig(agent_slots=5), obs_cfg=SMALL_OBS)


def _actions(arrays: SegmentArrays) -> pa.Table:
    """An actions table with an ego row for segment 0 only (and a non-ego row, to be ignored)."""
    n = TINY_STEPS - 1
    steer = np.linspace(-0.1, 0.1, n).astype(np.float32)
    accel = np.full(n, 0.5, np.float32)
    return pa.table(
        {
            "segment_id": [arrays.segment_id[0], arrays.segment_id[0]],
            "agent_index": pa.array([0, 1], pa.int32()),
            "s0_x_m": [TINY_ORIGIN[0, 0] + 0.25, 0.0],
            "s0_y_m": [TINY_ORIGIN[0, 1] - 0.125, 0.0],
            "s0_heading_rad": pa.array([2 * np.pi + 0.01, 0.0], pa.float32()),
            "s0_speed_mps": pa.array([4.5, 0.0], pa.float32()),
            "steer_rad": pa.array([steer, steer * 0], pa.list_(pa.float32())),
            "accel_mps2": pa.array([accel, accel * 0], pa.list_(pa.float32())),
        }
    )


# ----------------------------------------------------------------------------- tiny scene


def test_shapes_dtypes_and_local_frame(tiny_scene: Scene) -> None:
    s, arrays = tiny_scene, tiny_arrays()
    assert s.segment_id == ("tiny_000000", "tiny_000150") and s.dt_s == pytest.approx(0.1)
    assert s.batch_size == 2 and s.num_steps == TINY_STEPS - 1
    assert s.origin_xy.dtype == torch.float64 and s.ego_log.dtype == torch.float32
    np.testing.assert_array_equal(_np(s.origin_xy), TINY_ORIGIN)
    assert s.agent_xy.shape == (2, 5, TINY_STEPS, 2)  # 3 dataset slots padded to agent_slots
    assert s.agent_type.dtype == torch.int64 and s.road_cells.dtype == torch.int64
    np.testing.assert_allclose(_np(s.ego_log[:, 0, :2]), 0.0)
    local_x = arrays.x_m[:, 1:] - TINY_ORIGIN[:, None, None, 0]
    valid = arrays.valid[:, 1:]
    np.testing.assert_allclose(_np(s.agent_xy[:, :3, :, 0])[valid], local_x[valid], atol=1e-5)
    assert not _np(s.agent_valid[:, 3:]).any()
    np.testing.assert_array_equal(_np(s.agent_valid[:, :3]), valid)
    assert (_np(s.agent_xy)[~_np(s.agent_valid)] == 0).all()  # no city-scale junk when invalid
    np.testing.assert_array_equal(_np(s.agent_type[:, :3]), arrays.agent_type[:, 1:])
    np.testing.assert_allclose(_np(s.ego_size), [[4.5, 1.9], [4.8, 2.0]])
    np.testing.assert_allclose(_np(s.light_xy[0]), [[30.0, 5.0], [-10.0, -5.0]])
    np.testing.assert_array_equal(_np(s.light_valid), [[True, True], [False, False]])
    assert s.light_state.shape == (2, 2, TINY_STEPS) and int(s.light_state[0, 0, 7]) == 3


def test_ego_heading_unwrapped_and_signed_speed(tiny_scene: Scene) -> None:
    h = _np(tiny_scene.ego_log[1, :, 2])
    np.testing.assert_allclose(np.diff(h), 0.04, atol=1e-5)  # continuous across +-pi
    np.testing.assert_allclose(_np(tiny_scene.ego_log[1, :, 3]), -2.0, atol=1e-5)  # reversing
    np.testing.assert_allclose(_np(tiny_scene.ego_log[0, :, 3]), 5.0, atol=1e-5)
    np.testing.assert_allclose(_np(tiny_scene.ego_log[0, :, 0]), 0.5 * np.arange(TINY_STEPS))


def test_ego_start_from_actions_else_log() -> None:
    arrays = tiny_arrays()
    without = build_scenes(arrays, None, obs_cfg=SMALL_OBS)
    assert not _np(without.has_actions).any() and not _np(without.expert_actions).any()
    np.testing.assert_array_equal(_np(without.ego_start), _np(without.ego_log[:, 0]))
    s = build_scenes(arrays, _actions(arrays), obs_cfg=SMALL_OBS)
    np.testing.assert_array_equal(_np(s.has_actions), [True, False])
    # fitted s0 in the local frame; its heading moved to the log's branch (2 pi + 0.01 -> 0.01)
    np.testing.assert_allclose(_np(s.ego_start[0]), [0.25, -0.125, 0.01, 4.5], atol=1e-6)
    np.testing.assert_array_equal(_np(s.ego_start[1]), _np(s.ego_log[1, 0]))
    np.testing.assert_allclose(_np(s.expert_actions[0, :, 0]), np.linspace(-0.1, 0.1, 10), 1e-6)
    np.testing.assert_allclose(_np(s.expert_actions[0, :, 1]), 0.5)
    assert not _np(s.expert_actions[1]).any()


def test_actions_of_wrong_length_are_refused() -> None:
    arrays = tiny_arrays()
    table = _actions(arrays)
    short = pa.array([np.zeros(3, np.float32)] * 2, pa.list_(pa.float32()))
    table = table.set_column(table.schema.get_field_index("steer_rad"), "steer_rad", short)
    with pytest.raises(ValueError, match="steer_rad must hold 10"):
        build_scenes(arrays, table)


def test_road_edges_are_road_edge_polylines_with_straight_runs_merged(tiny_scene: Scene) -> None:
    """Same polylines (same length, every vertex on an edge), but no vertex where the polyline
    runs exactly straight on."""
    arrays = tiny_arrays()
    for s in range(2):
        pts = arrays.map_xy[s] - TINY_ORIGIN[s]
        poly, kind = arrays.map_polyline[s], arrays.map_type[s]
        linked = [
            i
            for i in range(len(pts) - 1)
            if poly[i] >= 0 and poly[i] == poly[i + 1] and kind[i] == MapFeatureType.ROAD_EDGE
        ]
        n = int(tiny_scene.edge_valid[s].sum())
        assert _np(tiny_scene.edge_valid[s, :n]).all() and 0 < n <= len(linked)
        a, b = _np(tiny_scene.edge_a[s, :n]), _np(tiny_scene.edge_b[s, :n])
        original = sum(np.linalg.norm(pts[i + 1] - pts[i]) for i in linked)
        assert np.isclose(np.linalg.norm(b - a, axis=1).sum(), original, rtol=1e-5)
        for i in linked:  # every original vertex lies on a merged edge
            d = point_segment_distance(np.repeat(pts[i][None], n, 0), a, b)
            assert d.min() < 1e-4
        u = (b - a) / np.linalg.norm(b - a, axis=1, keepdims=True)
        joined = np.linalg.norm(b[:-1] - a[1:], axis=1) < 1e-6
        turn = np.abs(u[:-1, 0] * u[1:, 1] - u[:-1, 1] * u[1:, 0])
        assert (turn[joined] > 1e-7).all()
    # counter-clockwise rectangle: the ego (inside) is on the left of every edge of segment 0
    a, b = _np(tiny_scene.edge_a[0]), _np(tiny_scene.edge_b[0])
    cross = (b[:, 0] - a[:, 0]) * (0 - a[:, 1]) - (b[:, 1] - a[:, 1]) * (0 - a[:, 0])
    assert (cross[_np(tiny_scene.edge_valid[0])] > 0).all()


def test_road_points_directions_and_types(tiny_scene: Scene) -> None:
    arrays = tiny_arrays()
    n = arrays.map_valid.sum(axis=1)
    np.testing.assert_array_equal(_np(tiny_scene.road_valid).sum(axis=1), n)
    xy, d = _np(tiny_scene.road_xy[0, : n[0]]), _np(tiny_scene.road_dir[0, : n[0]])
    np.testing.assert_allclose(xy, arrays.map_xy[0, : n[0]] - TINY_ORIGIN[0], atol=1e-4)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-6)
    poly = arrays.map_polyline[0, : n[0]]
    for i in range(n[0]):
        same_next = i + 1 < n[0] and poly[i + 1] == poly[i]
        ref = xy[i + 1] - xy[i] if same_next else xy[i] - xy[i - 1]  # last vertex: previous dir
        np.testing.assert_allclose(d[i], ref / np.linalg.norm(ref), atol=1e-5)
    np.testing.assert_array_equal(_np(tiny_scene.road_type[0, : n[0]]), arrays.map_type[0, : n[0]])


def test_route_resampled_by_arc_length(tiny_scene: Scene) -> None:
    spacing = SimConfig().route_spacing_m
    for s, route in enumerate(TINY_ROUTES):
        total = np.linalg.norm(np.diff(route, axis=0), axis=1).sum()
        n = int(np.floor(total / spacing)) + 1
        ok = _np(tiny_scene.route_valid[s])
        assert ok.sum() == n and ok[:n].all()
        s_m = _np(tiny_scene.route_s[s, :n])
        np.testing.assert_allclose(s_m, spacing * np.arange(n), atol=1e-5)
        xy = _np(tiny_scene.route_xy[s, :n]).astype(np.float64)
        # each point lies on the polyline at its arc length
        cum = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(route, axis=0), axis=1))]
        ref = np.stack([np.interp(s_m, cum, route[:, 0]), np.interp(s_m, cum, route[:, 1])], 1)
        np.testing.assert_allclose(xy, ref, atol=1e-4)
    np.testing.assert_allclose(_np(tiny_scene.route_xy[1, 3]), [1.2, 5.6], atol=1e-5)


def test_resample_route_edge_cases() -> None:
    xy = np.zeros((3, 3, 2))
    xy[0, 0] = [5.0, 5.0]  # a single vertex
    xy[2] = [[0.0, 0.0], [1.0, 0.0], [1.0, 0.0]]  # shorter than the spacing
    valid = np.array([[True, False, False], [False, False, False], [True, True, True]])
    out, s, ok = resample_route(xy, valid, 2.0)
    np.testing.assert_array_equal(ok[:, 0], [True, False, True])
    assert ok.sum() == 2
    np.testing.assert_allclose(out[0, 0], [5.0, 5.0])
    np.testing.assert_allclose(s[ok], 0.0)


# ----------------------------------------------------------------------------- spatial index


def _sampled_box_distance(a: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    """Distance from segment a-b to box [lo, hi] by dense sampling (an upper bound, tight)."""
    p = a + np.linspace(0.0, 1.0, 2001)[:, None] * (b - a)
    gap = np.maximum(np.maximum(lo - p, p - hi), 0.0)
    return float(np.linalg.norm(gap, axis=1).min())


def test_segment_box_distance_matches_sampling() -> None:
    rng = np.random.default_rng(0)
    a, b = rng.uniform(-20, 20, (400, 2)), rng.uniform(-20, 20, (400, 2))
    b[:20] = a[:20]  # degenerate segments
    b[20:40, 1] = a[20:40, 1]  # axis-parallel
    lo = rng.uniform(-10, 5, (400, 2))
    hi = lo + rng.uniform(0.5, 10, (400, 2))
    d = segment_box_distance(a, b, lo, hi)
    ref = np.array([_sampled_box_distance(*args) for args in zip(a, b, lo, hi, strict=True)])
    step = np.linalg.norm(b - a, axis=1) / 2000
    assert (d <= ref + 1e-9).all() and (ref - d <= step + 1e-9).all()
    assert (d == 0).sum() > 50  # many crossings, including segments through the box
    p = rng.uniform(-20, 20, (400, 2))
    t = np.linspace(0, 1, 2001)[None, :, None]
    ref = np.linalg.norm(a[:, None] + t * (b - a)[:, None] - p[:, None], axis=2).min(axis=1)
    np.testing.assert_allclose(point_segment_distance(p, a, b), ref, atol=0.03)


def _cells(scene: Scene, s: int) -> tuple[np.ndarray, np.ndarray]:
    """(C, 2) lower-left corners and centres of segment s's cells, flat order i * ny + j."""
    nx, ny = scene.grid_shape
    i, j = np.divmod(np.arange(nx * ny), ny)
    lo = _np(scene.grid_origin[s]).astype(np.float64) + np.stack([i, j], 1) * scene.grid_cell_m
    return lo, lo + 0.5 * scene.grid_cell_m


def _check_edge_cells(scene: Scene, margin: float, per_cell: int) -> int:
    """Brute-force check of ``edge_cells``; returns how many cells were full."""
    full, tol = 0, 1e-3
    for s in range(scene.batch_size):
        ok = _np(scene.edge_valid[s])
        a, b = _np(scene.edge_a[s])[ok].astype(float), _np(scene.edge_b[s])[ok].astype(float)
        lo, centre = _cells(scene, s)
        listed = _np(scene.edge_cells[s])
        for c in range(lo.shape[0]):
            box = segment_box_distance(a, b, lo[c], lo[c] + scene.grid_cell_m)
            dist_c = point_segment_distance(centre[c], a, b)
            row = listed[c][listed[c] >= 0]
            assert (listed[c][len(row) :] == -1).all()
            assert (box[row] <= margin + tol).all()
            assert (np.diff(dist_c[row]) >= -tol).all()  # nearest to the centre first
            near = np.flatnonzero(box <= margin - tol)
            if len(near) <= per_cell:
                assert set(near) <= set(row)
            else:
                full += 1
                assert len(row) == per_cell  # the per_cell nearest to the centre
                assert dist_c[row].max() <= np.sort(dist_c[box <= margin + tol])[per_cell - 1] + tol
    return full


def test_edge_cells_list_every_edge_within_margin(tiny_scene: Scene) -> None:
    cfg = SimConfig()
    assert _check_edge_cells(tiny_scene, cfg.edge_margin_m, cfg.edges_per_cell) == 0
    assert int((tiny_scene.edge_cells[0] >= 0).sum(-1).max()) >= 2  # a corner cell sees two sides


def test_edge_cells_keep_the_nearest_when_full() -> None:
    cfg = SimConfig(edges_per_cell=1, edge_margin_m=12.0)
    scene = build_scenes(tiny_arrays(), None, cfg, obs_cfg=SMALL_OBS)
    assert _check_edge_cells(scene, cfg.edge_margin_m, cfg.edges_per_cell) > 0


def test_edge_cells_on_a_synthetic_map(train_scene: Scene) -> None:
    cfg = SimConfig()
    scene = train_scene.take(torch.tensor([0]))
    _check_edge_cells(scene, cfg.edge_margin_m, cfg.edges_per_cell)


def test_road_cells_are_the_nearest_points(tiny_scene: Scene) -> None:
    n_points = SMALL_OBS.num_road_points
    assert tiny_scene.road_cells.shape[2] == n_points
    for s in range(2):
        ok = _np(tiny_scene.road_valid[s])
        pts = _np(tiny_scene.road_xy[s]).astype(float)
        _, centre = _cells(tiny_scene, s)
        listed = _np(tiny_scene.road_cells[s])
        d = np.linalg.norm(pts[None] - centre[:, None], axis=2)
        d[:, ~ok] = np.inf
        expect = np.sort(d, axis=1)[:, :n_points]
        got = np.take_along_axis(d, np.maximum(listed, 0), axis=1)
        got[listed < 0] = np.inf
        np.testing.assert_allclose(got, expect, rtol=1e-6)  # same distances, nearest first
        assert ((listed >= 0).sum(axis=1) == min(ok.sum(), n_points)).all()
    assert (_np(tiny_scene.road_cells[1])[:, 6:] == -1).all()  # 6 points: padded


def test_road_cells_on_a_synthetic_map(train_scene: Scene) -> None:
    n_points = ObservationConfig().num_road_points
    for s in range(train_scene.batch_size):
        ok = _np(train_scene.road_valid[s])
        pts = _np(train_scene.road_xy[s])[ok].astype(float)
        _, centre = _cells(train_scene, s)
        listed = _np(train_scene.road_cells[s])
        assert (listed >= 0).all() and (listed < ok.sum()).all()
        d = np.linalg.norm(pts[None] - centre[:, None], axis=2)
        expect = np.sort(d, axis=1)[:, :n_points]
        np.testing.assert_allclose(np.take_along_axis(d, listed, axis=1), expect, atol=1e-4)


def test_index_chunks_do_not_change_the_result(
    train_scene: Scene, sim_ds: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(spatial_module, "CHUNK_PAIRS", 5000)  # many chunks, some within a segment
    chunked = load_scenes(sim_ds, "train")
    assert torch.equal(chunked.edge_cells, train_scene.edge_cells)
    assert torch.equal(chunked.road_cells, train_scene.road_cells)


def test_grid_covers_map_and_ego_log(tiny_scene: Scene) -> None:
    nx, ny = tiny_scene.grid_shape
    cell = tiny_scene.grid_cell_m
    for s in range(2):
        lo = _np(tiny_scene.grid_origin[s])
        hi = lo + np.array([nx, ny]) * cell
        pts = np.concatenate(
            [
                _np(tiny_scene.road_xy[s])[_np(tiny_scene.road_valid[s])],
                _np(tiny_scene.ego_log[s, :, :2]),
            ]
        )
        assert (pts >= lo + cell - 1e-4).all() and (pts <= hi - 1e-4).all()


# ----------------------------------------------------------------------------- from a dataset


def test_load_scenes_ids_order_and_errors(sim_ds: Path) -> None:
    ids = load_segments(sim_ds, "train").segment_id.tolist()
    scene = load_scenes(sim_ds, "train")
    assert list(scene.segment_id) == sorted(ids) and len(ids) >= 3
    picked = [ids[2], ids[0]]
    sub = load_scenes(sim_ds, "train", segment_ids=picked)
    assert list(sub.segment_id) == picked
    np.testing.assert_array_equal(_np(sub.ego_log[0]), _np(scene.ego_log[2]))
    np.testing.assert_array_equal(_np(sub.origin_xy[1]), _np(scene.origin_xy[0]))
    with pytest.raises(RequestError, match=re.escape("nope_000000")):
        load_scenes(sim_ds, "train", segment_ids=[ids[0], "nope_000000"])
    test_ids = load_segments(sim_ds, "test").segment_id.tolist()
    with pytest.raises(RequestError, match="split 'train'"):
        load_scenes(sim_ds, "train", segment_ids=test_ids[:1])


def test_load_scenes_uses_the_fitted_actions(sim_ds: Path, train_scene: Scene) -> None:
    assert _np(train_scene.has_actions).all()
    actions = read_ego_actions(sim_ds, "train")
    assert actions is not None and actions.num_rows == train_scene.batch_size
    gap = np.linalg.norm(_np(train_scene.ego_start[:, :2] - train_scene.ego_log[:, 0, :2]), axis=1)
    assert gap.max() < 0.5
    dh = _np(train_scene.ego_start[:, 2] - train_scene.ego_log[:, 0, 2])
    assert np.abs(dh).max() < 0.2  # same heading branch as the log
    assert np.abs(_np(train_scene.expert_actions)).max() > 0


def test_synthetic_ego_drives_left_of_its_nearest_road_edge(train_scene: Scene) -> None:
    """The edge index finds, for each logged ego position, the nearest road edge, and the ego is
    on its left (the drivable side)."""
    s = train_scene
    xy = s.ego_log[:, ::10, :2]  # (B, N, 2)
    nx, ny = s.grid_shape
    ij = torch.floor((xy - s.grid_origin[:, None]) / s.grid_cell_m).long()
    cell = ij[..., 0].clamp(0, nx - 1) * ny + ij[..., 1].clamp(0, ny - 1)
    idx = torch.gather(s.edge_cells, 1, cell[..., None].expand(-1, -1, s.edge_cells.shape[2]))
    assert (idx[..., 0] >= 0).all()
    safe = idx.clamp(min=0)
    a = torch.gather(s.edge_a, 1, safe.flatten(1)[..., None].expand(-1, -1, 2)).view(*idx.shape, 2)
    b = torch.gather(s.edge_b, 1, safe.flatten(1)[..., None].expand(-1, -1, 2)).view(*idx.shape, 2)
    p = xy[:, :, None]
    d = b - a
    t = (((p - a) * d).sum(-1) / d.square().sum(-1).clamp(min=1e-9)).clamp(0, 1)
    dist = (p - a - t[..., None] * d).norm(dim=-1).masked_fill(idx < 0, float("inf"))
    k = dist.argmin(-1, keepdim=True)
    ak, dk = (
        a.gather(2, k[..., None].expand(-1, -1, 1, 2)),
        d.gather(2, k[..., None].expand(-1, -1, 1, 2)),
    )
    cross = dk[..., 0] * (p - ak)[..., 1] - dk[..., 1] * (p - ak)[..., 0]
    assert (cross > 0).float().mean() > 0.95


def test_iter_scene_batches(sim_ds: Path, train_scene: Scene) -> None:
    batches = list(iter_scene_batches(sim_ds, "train", batch_size=3))
    assert [b.batch_size for b in batches] == [3, train_scene.batch_size - 3]
    assert sum((b.segment_id for b in batches), ()) == train_scene.segment_id
    last = batches[-1]
    np.testing.assert_array_equal(_np(last.ego_start), _np(train_scene.ego_start[3:]))
    np.testing.assert_array_equal(_np(last.agent_xy), _np(train_scene.agent_xy[3:]))
    some = list(
        iter_scene_batches(sim_ds, "train", 1, segment_ids=list(train_scene.segment_id[:2]))
    )
    assert [b.segment_id for b in some] == [train_scene.segment_id[:1], train_scene.segment_id[1:2]]
    with pytest.raises(RequestError):
        next(iter_scene_batches(sim_ds, "train", 2, segment_ids=["nope"]))
    with pytest.raises(ValueError, match="batch_size"):
        next(iter_scene_batches(sim_ds, "train", 0))


def test_select_segments_keeps_order_and_fields(tiny: SegmentArrays) -> None:
    sel = select_segments(tiny, ["tiny_000150", "tiny_000000", "tiny_000150"])
    assert sel.segment_id.tolist() == ["tiny_000150", "tiny_000000", "tiny_000150"]
    np.testing.assert_array_equal(sel.map_xy[1], tiny.map_xy[0])
    assert sel.dt_s == tiny.dt_s
    assert dataclasses.replace(sel).num_segments == 3


def test_scene_take_and_device_roundtrip(tiny_scene: Scene) -> None:
    one = tiny_scene.take(torch.tensor([1]))
    assert one.segment_id == ("tiny_000150",) and one.edge_cells.shape[0] == 1
    assert tiny_scene.device == torch.device("cpu")
