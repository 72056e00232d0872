"""Assemble :class:`~bcsac.sim.scene.Scene` batches from a dataset's arrays: local frame, ego start
and expert actions, road edges, road points, lights, the resampled route and the per-segment
spatial index (:mod:`bcsac.sim.spatial`). Reading them from a dataset folder is
:mod:`bcsac.sim.load`.

Everything is vectorised with numpy over segments, agents, points and cells; only the spatial
index loops, over chunks of segments, to keep its memory bounded. Shapes: ``S`` segments, ``A1``
agent slots in the dataset (0 = ego), ``K`` steps, ``P`` map points, ``E`` road-edge segments.

>>> scene = build_scenes(load_segments("DS", "train"), None)   # doctest: +SKIP
>>> scene.ego_log.shape                                        # (B, 151, 4)
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import torch

from bcsac.datasets.api import SegmentArrays
from bcsac.errors import DataError, RequestError
from bcsac.geometry import wrap_angle
from bcsac.schema import MapFeatureType
from bcsac.sim.config import ObservationConfig, SimConfig
from bcsac.sim.scene import Scene
from bcsac.sim.spatial import edge_cell_index, make_grid, road_cell_index

__all__ = ["build_scenes", "select_segments"]

log = logging.getLogger(__name__)

_EPS = 1e-12


# ----------------------------------------------------------------------------- small helpers


def _compact(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """(S, N) bool -> (row, col, pos, width): True entries moved to the front of their row.

    ``row, col`` index the True entries, ``pos`` their position in the compacted row, ``width``
    the largest count per row.
    """
    row, col = np.nonzero(mask)
    counts = mask.sum(axis=1)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    pos = np.arange(row.shape[0]) - starts[row]
    return row, col, pos, int(counts.max()) if counts.size else 0


def _padded(mask: np.ndarray, values: np.ndarray, width: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Compact ``values`` (S, N, ...) to the entries of ``mask`` (S, N) -> (S, W, ...), (S, W)."""
    row, col, pos, w = _compact(mask)
    w = max(w, width)
    out = np.zeros((mask.shape[0], w) + values.shape[2:], dtype=values.dtype)
    out[row, pos] = values[row, col]
    valid = np.zeros((mask.shape[0], w), bool)
    valid[row, pos] = True
    return out, valid


def select_segments(
    arrays: SegmentArrays, segment_ids: list[str], where: str = "these segments"
) -> SegmentArrays:
    """The segments ``segment_ids`` of ``arrays``, in that order. RequestError names unknown
    ids."""
    wanted = np.asarray(segment_ids, dtype=str)
    order = np.argsort(arrays.segment_id)
    sorted_ids = arrays.segment_id[order]
    pos = np.clip(np.searchsorted(sorted_ids, wanted), 0, max(sorted_ids.shape[0] - 1, 0))
    found = sorted_ids[pos] == wanted if sorted_ids.size else np.zeros(wanted.shape, bool)
    if not found.all():
        missing = wanted[~found].tolist()
        shown = ", ".join(missing[:10]) + (" ..." if len(missing) > 10 else "")
        raise RequestError(f"{len(missing)} segment ids are not in {where}: {shown}")
    rows = order[pos]
    n = arrays.num_segments
    return dataclasses.replace(
        arrays,
        **{
            f.name: getattr(arrays, f.name)[rows]
            for f in dataclasses.fields(arrays)
            if isinstance(getattr(arrays, f.name), np.ndarray)
            and getattr(arrays, f.name).shape[:1] == (n,)
        },
    )


# ----------------------------------------------------------------------------- ego and agents


def _unwrap_time(heading_rad: np.ndarray) -> np.ndarray:
    """(..., K) headings -> continuous along the last axis (first value kept)."""
    h = np.asarray(heading_rad, np.float64)
    step = wrap_angle(np.diff(h, axis=-1))
    return np.concatenate([h[..., :1], h[..., :1] + np.cumsum(step, axis=-1)], axis=-1)


@dataclass(frozen=True)
class _EgoArrays:
    origin_xy: np.ndarray  # (S, 2) float64
    ego_log: np.ndarray  # (S, K, 4)
    ego_start: np.ndarray  # (S, 4)
    expert_actions: np.ndarray  # (S, K-1, 2)
    has_actions: np.ndarray  # (S,)


def _ego(arrays: SegmentArrays, actions: pa.Table | None) -> _EgoArrays:
    """Local frame origin, logged ego states, start state and expert actions of every segment."""
    origin = np.stack([arrays.x_m[:, 0, 0], arrays.y_m[:, 0, 0]], axis=1)
    heading = _unwrap_time(arrays.heading_rad[:, 0])
    speed = arrays.vx_mps[:, 0] * np.cos(heading) + arrays.vy_mps[:, 0] * np.sin(heading)
    ego_log = np.stack(
        [arrays.x_m[:, 0] - origin[:, :1], arrays.y_m[:, 0] - origin[:, 1:], heading, speed],
        axis=-1,
    )
    n_s, n_k = ego_log.shape[:2]
    start, expert = ego_log[:, 0].copy(), np.zeros((n_s, n_k - 1, 2))
    has = np.zeros(n_s, bool)
    if actions is not None and actions.num_rows:
        rows, fit = _ego_action_rows(arrays.segment_id, actions, n_k - 1)
        has[rows] = True
        h0 = fit["s0_heading_rad"]
        h0 = h0 + 2.0 * np.pi * np.round((heading[rows, 0] - h0) / (2.0 * np.pi))
        start[rows] = np.stack(
            [
                fit["s0_x_m"] - origin[rows, 0],
                fit["s0_y_m"] - origin[rows, 1],
                h0,
                fit["s0_speed_mps"],
            ],
            axis=1,
        )
        expert[rows] = np.stack([fit["steer_rad"], fit["accel_mps2"]], axis=-1)
    return _EgoArrays(origin, ego_log, start, expert, has)


def _ego_action_rows(
    segment_id: np.ndarray, actions: pa.Table, n_actions: int
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Ego rows of ``actions`` matched to ``segment_id`` -> (segment rows, column arrays)."""
    table = actions.filter(pc.equal(actions["agent_index"], 0))
    ids = table["segment_id"].to_numpy(zero_copy_only=False).astype(str)
    order = np.argsort(segment_id)
    pos = np.clip(np.searchsorted(segment_id[order], ids), 0, max(segment_id.shape[0] - 1, 0))
    keep = segment_id[order][pos] == ids
    out: dict[str, np.ndarray] = {}
    for name in ("s0_x_m", "s0_y_m", "s0_heading_rad", "s0_speed_mps"):
        out[name] = table[name].to_numpy().astype(np.float64)[keep]
    for name in ("steer_rad", "accel_mps2"):
        flat = pc.list_flatten(table[name]).to_numpy(zero_copy_only=False)
        if flat.shape[0] != table.num_rows * n_actions:
            raise DataError(f"actions.{name} must hold {n_actions} values per row")
        out[name] = flat.reshape(table.num_rows, n_actions).astype(np.float64)[keep]
    return order[pos][keep], out


def _agents(arrays: SegmentArrays, origin: np.ndarray, slots: int) -> dict[str, np.ndarray]:
    """Other agents (dataset slots 1..) in the local frame, padded to ``slots``; 0 where invalid."""
    valid = arrays.valid[:, 1:]
    n_s, n_a, n_k = valid.shape
    pad = max(slots - n_a, 0)

    def _pad(a: np.ndarray) -> np.ndarray:
        return np.pad(a, [(0, 0), (0, pad)] + [(0, 0)] * (a.ndim - 2))

    x_m = arrays.x_m[:, 1:] - origin[:, None, None, 0]
    xy = np.stack([x_m, arrays.y_m[:, 1:] - origin[:, None, None, 1]], axis=-1)
    vel = np.stack([arrays.vx_mps[:, 1:], arrays.vy_mps[:, 1:]], axis=-1)
    return {
        "agent_xy": _pad(np.where(valid[..., None], xy, 0.0)),
        "agent_heading": _pad(np.where(valid, arrays.heading_rad[:, 1:], 0.0)),
        "agent_vel": _pad(np.where(valid[..., None], vel, 0.0)),
        "agent_size": _pad(np.stack([arrays.length_m[:, 1:], arrays.width_m[:, 1:]], axis=-1)),
        "agent_type": _pad(arrays.agent_type[:, 1:].astype(np.int64)),
        "agent_valid": _pad(valid),
    }


# ----------------------------------------------------------------------------- map, lights, route


def _dropped_vertices(local_xy: np.ndarray, linked: np.ndarray, tolerance_m: float) -> np.ndarray:
    """(S, P) bool: road-edge vertices the simplified polylines skip.

    A chord across a run of constant curvature k and length l strays l^2 k / 8 from the arc, so
    each interior vertex spends sqrt(|turn| * l / (8 tol)) of a budget (l = its mean segment
    length, turn = its turning angle) and a new vertex is kept each time the running budget of the
    polyline passes an integer: curves keep a vertex every sqrt(8 tol / k) m, straight runs none,
    sharp corners all of theirs. Polyline ends are always kept."""
    d = np.diff(local_xy, axis=1)
    seg = np.linalg.norm(d, axis=-1)
    turn = np.abs(
        np.arctan2(
            d[:, :-1, 0] * d[:, 1:, 1] - d[:, :-1, 1] * d[:, 1:, 0],
            (d[:, :-1] * d[:, 1:]).sum(-1),
        )
    )
    interior = np.zeros(linked.shape[:1] + (linked.shape[1] + 1,), bool)
    interior[:, 1:-1] = linked[:, :-1] & linked[:, 1:]
    spend = np.zeros(interior.shape)
    spend[:, 1:-1] = np.sqrt(turn * 0.5 * (seg[:, :-1] + seg[:, 1:]) / (8.0 * tolerance_m))
    spend = np.where(interior, spend, 1.0)  # a polyline start (or lone vertex) opens a bucket
    bucket = np.floor(np.cumsum(spend, axis=1))
    new_bucket = np.ones(interior.shape, bool)
    new_bucket[:, 1:] = bucket[:, 1:] != bucket[:, :-1]
    return interior & ~new_bucket


def _road_edges(
    arrays: SegmentArrays, local_xy: np.ndarray, tolerance_m: float
) -> dict[str, np.ndarray]:
    """ROAD_EDGE polylines -> (S, E, 2) segment ends and (S, E) mask: consecutive vertices of one
    polyline after simplifying it to within about ``tolerance_m`` (:func:`_dropped_vertices`)."""
    is_edge = arrays.map_valid & (arrays.map_type == MapFeatureType.ROAD_EDGE)
    linked = (arrays.map_polyline[:, 1:] == arrays.map_polyline[:, :-1]) & is_edge[:, 1:]
    linked &= is_edge[:, :-1]
    keep = is_edge & ~_dropped_vertices(local_xy, linked, tolerance_m)
    pts, pts_valid = _padded(keep, local_xy)
    poly, _ = _padded(keep, arrays.map_polyline[..., None].astype(np.int64))
    mask = (poly[:, 1:, 0] == poly[:, :-1, 0]) & pts_valid[:, 1:] & pts_valid[:, :-1]
    ends = np.concatenate([pts[:, :-1], pts[:, 1:]], axis=-1)
    packed, valid = _padded(mask, ends)
    return {"edge_a": packed[..., :2], "edge_b": packed[..., 2:], "edge_valid": valid}


def _road_points(arrays: SegmentArrays, local_xy: np.ndarray) -> dict[str, np.ndarray]:
    """Every map vertex with its unit polyline direction and type, valid ones first."""
    poly, valid = arrays.map_polyline, arrays.map_valid
    delta = np.diff(local_xy, axis=1)
    linked = (poly[:, 1:] == poly[:, :-1]) & valid[:, 1:] & valid[:, :-1]
    fwd = np.concatenate([np.where(linked[..., None], delta, 0.0), np.zeros_like(delta[:, :1])], 1)
    back = np.concatenate([np.zeros_like(delta[:, :1]), np.where(linked[..., None], delta, 0.0)], 1)
    has_next = np.concatenate([linked, np.zeros_like(linked[:, :1])], axis=1)
    direction = np.where(has_next[..., None], fwd, back)
    direction /= np.maximum(np.linalg.norm(direction, axis=-1, keepdims=True), _EPS)
    packed, road_valid = _padded(valid, np.concatenate([local_xy, direction], axis=-1))
    road_type, _ = _padded(valid, arrays.map_type.astype(np.int64))
    return {
        "road_xy": packed[..., :2],
        "road_dir": packed[..., 2:],
        "road_type": road_type,
        "road_valid": road_valid,
    }


def _lights(arrays: SegmentArrays, origin: np.ndarray) -> dict[str, np.ndarray]:
    """Traffic lights in the local frame, valid ones first."""
    xy, valid = _padded(arrays.light_valid, arrays.light_xy - origin[:, None])
    state, _ = _padded(arrays.light_valid, arrays.light_state.astype(np.int64))
    return {"light_xy": xy, "light_state": state, "light_valid": valid}


def resample_route(
    route_xy: np.ndarray, route_valid: np.ndarray, spacing_m: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(S, R, 2) polylines with (S, R) masks -> points every ``spacing_m`` of arc length.

    Returns ``xy (S, Q, 2)``, ``s (S, Q)`` arc length from the first vertex, ``valid (S, Q)``;
    the last point is the last multiple of ``spacing_m`` not past the polyline's end.
    """
    xy, valid = _padded(route_valid, route_xy, width=2)
    n_s, n_r = valid.shape
    seg_len = np.linalg.norm(np.diff(xy, axis=1), axis=-1) * (valid[:, 1:] & valid[:, :-1])
    cum = np.concatenate([np.zeros((n_s, 1)), np.cumsum(seg_len, axis=1)], axis=1)
    total, n_valid = cum[:, -1], valid.sum(axis=1)
    n_out = np.where(n_valid > 0, np.floor(total / spacing_m + 1e-9).astype(np.int64) + 1, 0)
    s = np.arange(max(int(n_out.max(initial=0)), 1)) * spacing_m
    big = float(total.max(initial=0.0)) + s[-1] + 1.0
    rows = np.arange(n_s)[:, None]
    flat = np.searchsorted((cum + rows * big).ravel(), (s[None] + rows * big).ravel(), "right")
    k = flat.reshape(n_s, -1) - 1 - rows * n_r
    k = np.clip(k, 0, np.maximum(n_valid - 2, 0)[:, None])
    k1 = np.minimum(k + 1, n_r - 1)
    frac = (s[None] - cum[rows, k]) / np.maximum(seg_len[rows, np.minimum(k, n_r - 2)], _EPS)
    frac = np.clip(frac, 0.0, 1.0)
    frac = np.where(n_valid[:, None] > 1, frac, 0.0)
    out = xy[rows, k] + frac[..., None] * (xy[rows, k1] - xy[rows, k])
    out_valid = np.arange(s.shape[0])[None] < n_out[:, None]
    return np.where(out_valid[..., None], out, 0.0), np.where(out_valid, s[None], 0.0), out_valid


# ----------------------------------------------------------------------------- assembly


def _tensor(a: np.ndarray, device: torch.device) -> torch.Tensor:
    """float -> float32, integer -> int64, bool -> bool, on ``device``."""
    if a.dtype.kind == "f":
        return torch.as_tensor(np.ascontiguousarray(a, np.float32), device=device)
    if a.dtype.kind in "iu":
        return torch.as_tensor(np.ascontiguousarray(a, np.int64), device=device)
    return torch.as_tensor(np.ascontiguousarray(a, bool), device=device)


def build_scenes(
    arrays: SegmentArrays,
    actions: pa.Table | None = None,
    cfg: SimConfig | None = None,
    device: torch.device | str = "cpu",
    *,
    obs_cfg: ObservationConfig | None = None,
) -> Scene:
    """Every segment of ``arrays`` as one :class:`Scene` on ``device``.

    ``actions`` is the dataset's ``actions`` table (or its ego rows; other rows are ignored):
    where the ego has a row, its fitted ``s0_*`` is the start state and ``steer_rad`` /
    ``accel_mps2`` the expert actions. ``obs_cfg.num_road_points`` sets the width of
    ``road_cells``.
    """
    cfg, obs_cfg = cfg or SimConfig(), obs_cfg or ObservationConfig()
    dev = torch.device(device)
    ego = _ego(arrays, actions)
    local_map = arrays.map_xy - ego.origin_xy[:, None]
    parts: dict[str, np.ndarray] = {
        **_agents(arrays, ego.origin_xy, cfg.agent_slots),
        **_road_edges(arrays, local_map, cfg.edge_tolerance_m),
        **_road_points(arrays, local_map),
        **_lights(arrays, ego.origin_xy),
    }
    local_route = arrays.route_xy - ego.origin_xy[:, None]
    parts["route_xy"], parts["route_s"], parts["route_valid"] = resample_route(
        local_route, arrays.route_valid, cfg.route_spacing_m
    )
    grid = make_grid(ego.ego_log[..., :2], parts["road_xy"], parts["road_valid"], cfg.grid_cell_m)
    parts["edge_cells"] = edge_cell_index(
        grid,
        parts["edge_a"],
        parts["edge_b"],
        parts["edge_valid"],
        cfg.edge_margin_m,
        cfg.edges_per_cell,
    )
    listed = int((parts["edge_cells"] >= 0).sum(-1).max()) if parts["edge_cells"].size else 0
    parts["edge_cells"] = parts["edge_cells"][..., : max(listed, 1)]  # no all-padding columns
    parts["road_cells"] = road_cell_index(
        grid, parts["road_xy"], parts["road_valid"], obs_cfg.num_road_points
    )
    parts["grid_origin"] = grid.origin
    sizes = np.stack([arrays.length_m[:, 0], arrays.width_m[:, 0]], axis=1)
    for name in ("ego_log", "ego_start", "expert_actions", "has_actions"):
        parts[name] = getattr(ego, name)
    return Scene(
        segment_id=tuple(str(s) for s in arrays.segment_id),
        dt_s=float(arrays.dt_s),
        origin_xy=torch.as_tensor(ego.origin_xy, dtype=torch.float64, device=dev),
        ego_size=_tensor(sizes, dev),
        grid_cell_m=grid.cell_m,
        grid_shape=(grid.nx, grid.ny),
        **{name: _tensor(value, dev) for name, value in parts.items()},
    )
