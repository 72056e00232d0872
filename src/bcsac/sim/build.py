"""Build :class:`~bcsac.sim.scene.Scene` batches from a dataset: local frame, ego start and expert
actions, road edges, road points, lights, the resampled route and the per-segment spatial index.

Everything is vectorised with numpy over segments, agents, points and cells; only the spatial
index loops, over chunks of segments, to keep its memory bounded. Shapes: ``S`` segments, ``A1``
agent slots in the dataset (0 = ego), ``K`` steps, ``P`` map points, ``E`` road-edge segments.

>>> scene = load_scenes("DS", "train")          # doctest: +SKIP
>>> scene.ego_log.shape                          # (B, 151, 4)
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import torch
from scipy.spatial import cKDTree

from bcsac.datasets.api import SegmentArrays, load_segments, read_table
from bcsac.datasets.io import read_manifest
from bcsac.errors import DataError, RequestError
from bcsac.geometry import group_starts, wrap_angle
from bcsac.schema import MapFeatureType
from bcsac.sim.config import ObservationConfig, SimConfig
from bcsac.sim.scene import Scene

__all__ = ["build_scenes", "load_scenes", "iter_scene_batches", "select_segments"]

log = logging.getLogger(__name__)

ACTION_COLUMNS = [
    "segment_id",
    "agent_index",
    "s0_x_m",
    "s0_y_m",
    "s0_heading_rad",
    "s0_speed_mps",
    "steer_rad",
    "accel_mps2",
]
"""Columns of the ``actions`` table the simulator reads (ego rows: ``agent_index == 0``)."""
GRID_MARGIN_CELLS = 1
"""The index grid extends this many cells beyond the map and ego-log bounding box."""
CHUNK_PAIRS = 1 << 20
"""Work per chunk of the spatial index: (cell, edge) candidate pairs or (cell, point) results."""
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


# ----------------------------------------------------------------------------- spatial index


@dataclass(frozen=True)
class Grid:
    """The index grid of ``S`` segments: one shape, a lower-left corner per segment."""

    origin: np.ndarray
    """(S, 2) lower-left corner, local frame, m."""
    cell_m: float
    nx: int
    ny: int

    @property
    def num_cells(self) -> int:
        return self.nx * self.ny

    def centres(self) -> np.ndarray:
        """(C, 2) centres of every cell in flat order (i * ny + j), relative to the origin."""
        i, j = np.divmod(np.arange(self.num_cells), self.ny)
        return (np.stack([i, j], axis=1) + 0.5) * self.cell_m


def make_grid(
    ego_xy: np.ndarray, road_xy: np.ndarray, road_valid: np.ndarray, cell_m: float
) -> Grid:
    """Grid over the bounding box of each segment's road points (S, P, 2) and ego path (S, K, 2),
    plus ``GRID_MARGIN_CELLS``; (nx, ny) is the largest over the segments."""
    pts = np.concatenate([ego_xy, road_xy], axis=1)
    mask = np.concatenate([np.ones(ego_xy.shape[:2], bool), road_valid], axis=1)[..., None]
    lo = np.where(mask, pts, np.inf).min(axis=1)
    hi = np.where(mask, pts, -np.inf).max(axis=1)
    margin = GRID_MARGIN_CELLS * cell_m
    n = np.ceil((hi - lo + 2.0 * margin) / cell_m).astype(np.int64).max(axis=0, initial=1)
    return Grid(origin=lo - margin, cell_m=float(cell_m), nx=int(n[0]), ny=int(n[1]))


def point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(..., 2) points, segment ends -> (...) distance from each point to its segment, m."""
    dx, dy = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
    inv_len_sq = 1.0 / np.maximum(dx * dx + dy * dy, _EPS)
    return np.sqrt(
        _point_segment_sq(p[..., 0], p[..., 1], a[..., 0], a[..., 1], dx, dy, inv_len_sq)
    )


def _point_segment_sq(
    px: np.ndarray,
    py: np.ndarray,
    ax: np.ndarray,
    ay: np.ndarray,
    dx: np.ndarray,
    dy: np.ndarray,
    inv_len_sq: np.ndarray,
) -> np.ndarray:
    """Squared distance from points (px, py) to segments a + t (dx, dy), all (N,)."""
    rx, ry = px - ax, py - ay
    t = np.clip((rx * dx + ry * dy) * inv_len_sq, 0.0, 1.0)
    rx -= t * dx
    ry -= t * dy
    return rx * rx + ry * ry


def _slab(a: np.ndarray, d: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, ...]:
    """Parameter interval (t_in, t_out) of a + t d inside [lo, hi] along one axis, all (N,)."""
    flat = np.abs(d) < _EPS
    inv = 1.0 / np.where(flat, 1.0, d)
    t_a, t_b = (lo - a) * inv, (hi - a) * inv
    inside = (a >= lo) & (a <= hi)
    big = np.where(inside, np.inf, -np.inf)
    return np.where(flat, -big, np.minimum(t_a, t_b)), np.where(flat, big, np.maximum(t_a, t_b))


def segment_box_distance(
    a: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray
) -> np.ndarray:
    """(..., 2) segments a-b, axis-aligned boxes [lo, hi] (broadcast) -> (...) distance, 0 where
    they meet.

    Two disjoint convex polygons are closest at a vertex of one of them, so apart from the
    crossing test (slab clipping) this is the smallest of the endpoint-to-box and
    corner-to-segment distances.
    """
    ax, ay, dx, dy = a[..., 0], a[..., 1], b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
    x_in, x_out = _slab(ax, dx, lo[..., 0], hi[..., 0])
    y_in, y_out = _slab(ay, dy, lo[..., 1], hi[..., 1])
    meets = np.maximum(np.maximum(x_in, y_in), 0.0) <= np.minimum(np.minimum(x_out, y_out), 1.0)
    best = np.full(np.broadcast_shapes(ax.shape, lo[..., 0].shape), np.inf)
    for p in (a, b):
        gx = np.maximum(np.maximum(lo[..., 0] - p[..., 0], p[..., 0] - hi[..., 0]), 0.0)
        gy = np.maximum(np.maximum(lo[..., 1] - p[..., 1], p[..., 1] - hi[..., 1]), 0.0)
        np.minimum(best, gx * gx + gy * gy, out=best)
    inv_len_sq = 1.0 / np.maximum(dx * dx + dy * dy, _EPS)
    for cx in (lo[..., 0], hi[..., 0]):
        for cy in (lo[..., 1], hi[..., 1]):
            np.minimum(best, _point_segment_sq(cx, cy, ax, ay, dx, dy, inv_len_sq), out=best)
    return np.where(meets, 0.0, np.sqrt(best))


def _segment_chunks(per_segment: np.ndarray, limit: int) -> list[np.ndarray]:
    """Split segments 0..S-1 into consecutive groups of about ``limit`` work each."""
    before = np.cumsum(per_segment) - per_segment
    chunk = (before // max(limit, 1)).astype(np.int64)
    return [np.flatnonzero(chunk == c) for c in np.unique(chunk)]


def _edge_candidates(
    grid: Grid, seg: np.ndarray, a: np.ndarray, b: np.ndarray, margin_m: float
) -> tuple[np.ndarray, ...]:
    """Cells of the margin-grown bounding box of each edge -> (pair edge, cell i, cell j)."""
    rel_lo = (np.minimum(a, b) - grid.origin[seg] - margin_m) / grid.cell_m
    rel_hi = (np.maximum(a, b) - grid.origin[seg] + margin_m) / grid.cell_m
    top = np.array([grid.nx - 1, grid.ny - 1])
    lo = np.clip(np.floor(rel_lo), 0, top).astype(np.int64)
    hi = np.clip(np.floor(rel_hi), 0, top).astype(np.int64)
    span = hi - lo + 1
    counts = span[:, 0] * span[:, 1]
    edge = np.repeat(np.arange(seg.shape[0]), counts)
    k = np.arange(edge.shape[0]) - np.repeat(np.cumsum(counts) - counts, counts)
    di, dj = np.divmod(k, span[edge, 1])
    return edge, lo[edge, 0] + di, lo[edge, 1] + dj


def edge_cell_index(
    grid: Grid,
    edge_a: np.ndarray,
    edge_b: np.ndarray,
    edge_valid: np.ndarray,
    margin_m: float,
    per_cell: int,
) -> np.ndarray:
    """(S, E, 2) edges -> (S, C, M) int64: per cell, the edges within ``margin_m`` of its square,
    nearest to its centre first, -1 padded (a cell with more keeps the ``per_cell`` nearest)."""
    n_s, n_c = edge_valid.shape[0], grid.num_cells
    out = np.full((n_s, n_c, per_cell), -1, np.int64)
    seg_all, idx_all = np.nonzero(edge_valid)
    cells_per_edge = np.prod(
        np.ceil((np.abs(edge_b - edge_a)[seg_all, idx_all] + 2 * margin_m) / grid.cell_m) + 1,
        axis=1,
    )
    work = np.bincount(seg_all, weights=cells_per_edge, minlength=n_s)
    half_diag_m = grid.cell_m / np.sqrt(2.0)
    truncated = 0
    for rows in _segment_chunks(work, CHUNK_PAIRS):
        pick = slice(*np.searchsorted(seg_all, [rows[0], rows[-1] + 1]))
        seg, idx = seg_all[pick], idx_all[pick]
        a, b = edge_a[seg, idx], edge_b[seg, idx]
        pair, ci, cj = _edge_candidates(grid, seg, a, b, margin_m)
        box_lo = grid.origin[seg[pair]] + np.stack([ci, cj], axis=1) * grid.cell_m
        centre_m = point_segment_distance(box_lo + 0.5 * grid.cell_m, a[pair], b[pair])
        # the box is within margin when its centre is; beyond margin + half diagonal it is not
        unsure = np.flatnonzero((centre_m > margin_m) & (centre_m <= margin_m + half_diag_m))
        box_m = segment_box_distance(
            a[pair[unsure]], b[pair[unsure]], box_lo[unsure], box_lo[unsure] + grid.cell_m
        )
        near = centre_m <= margin_m
        near[unsure[box_m <= margin_m]] = True
        pair, ci, cj, centre_m = pair[near], ci[near], cj[near], centre_m[near]
        key = seg[pair] * n_c + ci * grid.ny + cj
        # one sort by cell, then distance: distances are < margin + cell, so key * span + d
        order = np.argsort(key * (2.0 * (margin_m + grid.cell_m)) + centre_m, kind="stable")
        starts = np.flatnonzero(group_starts(key[order]))
        rank = np.arange(order.shape[0]) - np.repeat(starts, np.diff(np.append(starts, order.size)))
        keep = rank < per_cell
        truncated += int((rank == per_cell).sum())
        sel = order[keep]
        out[seg[pair[sel]], (ci * grid.ny + cj)[sel], rank[keep]] = idx[pair[sel]]
    if truncated:
        log.debug("%d cells list more than %d road edges; kept the nearest", truncated, per_cell)
    return out


def road_cell_index(
    grid: Grid, road_xy: np.ndarray, road_valid: np.ndarray, per_cell: int
) -> np.ndarray:
    """(S, Pm, 2) road points -> (S, C, P) int64: the ``per_cell`` points nearest to each cell
    centre, nearest first, -1 padded.

    One k-d tree holds every segment, segment ``s`` shifted by ``s * shift`` along x, so a
    query never reaches another segment before its own points run out.
    """
    n_s, n_c = road_valid.shape[0], grid.num_cells
    out = np.full((n_s, n_c, per_cell), -1, np.int64)
    seg, idx = np.nonzero(road_valid)
    if seg.size == 0 or per_cell == 0:
        return out
    centres = grid.origin[:, None] + grid.centres()[None]  # (S, C, 2)
    extent = max(float(np.abs(road_xy[seg, idx]).max()), float(np.abs(centres).max()), 1.0)
    shift = np.array([8.0 * extent + 1e3, 0.0])
    tree = cKDTree(road_xy[seg, idx] + seg[:, None] * shift)
    per_segment = np.full(n_s, n_c * per_cell)
    for rows in _segment_chunks(per_segment, CHUNK_PAIRS):
        query = centres[rows] + rows[:, None, None] * shift
        _, nn = tree.query(query.reshape(-1, 2), k=per_cell, workers=-1)
        nn = nn.reshape(rows.shape[0], n_c, per_cell)
        hit = nn < seg.shape[0]
        nn = np.where(hit, nn, 0)
        hit &= seg[nn] == rows[:, None, None]
        out[rows] = np.where(hit, idx[nn], -1)
    return out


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


# ----------------------------------------------------------------------------- from a dataset


def read_ego_actions(ds: Path | str, split: str) -> pa.Table | None:
    """The ego rows of the ``actions`` table of ``split`` (None when the dataset has none)."""
    if "actions" not in read_manifest(Path(ds)).get("tables", {}):
        return None
    table = read_table(ds, "actions", split, columns=ACTION_COLUMNS)
    return table.filter(pc.equal(table["agent_index"], 0))


def read_split(
    ds: Path | str, split: str, segment_ids: list[str] | None = None
) -> tuple[SegmentArrays, pa.Table | None, list[str]]:
    """The split's arrays, its ego ``actions`` rows (None without the table) and the segment ids
    to use (``segment_ids``, default every one), read once; RequestError names the ids that are
    not in the split."""
    arrays = load_segments(ds, split)
    ids = arrays.segment_id.tolist() if segment_ids is None else list(segment_ids)
    select_segments(arrays, ids, f"split {split!r} of {ds}")  # unknown ids fail here
    return arrays, read_ego_actions(ds, split), ids


def load_scenes(
    ds: Path | str,
    split: str = "train",
    segment_ids: list[str] | None = None,
    cfg: SimConfig | None = None,
    obs_cfg: ObservationConfig | None = None,
    device: torch.device | str = "cpu",
) -> Scene:
    """The segments ``segment_ids`` (in that order; default every one, sorted) of ``split`` in
    dataset ``ds`` as one Scene, with the ego's fitted actions when the dataset has them.

    RequestError names the ids that are not in the split.
    """
    arrays = load_segments(ds, split)
    if segment_ids is not None:
        arrays = select_segments(arrays, list(segment_ids), f"split {split!r} of {ds}")
    return build_scenes(arrays, read_ego_actions(ds, split), cfg, device, obs_cfg=obs_cfg)


def iter_scene_batches(
    ds: Path | str,
    split: str = "train",
    batch_size: int = 256,
    segment_ids: list[str] | None = None,
    cfg: SimConfig | None = None,
    obs_cfg: ObservationConfig | None = None,
    device: torch.device | str = "cpu",
) -> Iterator[Scene]:
    """:func:`load_scenes` in batches of at most ``batch_size`` segments, in order.

    The split's numpy arrays are read once; each batch's tensors and spatial index are built
    when it is reached, so device memory holds one batch at a time.
    """
    if batch_size < 1:
        raise RequestError(f"batch_size must be at least 1, not {batch_size}")
    arrays, actions, ids = read_split(ds, split, segment_ids)  # unknown ids fail before any batch
    for start in range(0, len(ids), batch_size):
        batch = select_segments(arrays, ids[start : start + batch_size])
        yield build_scenes(batch, actions, cfg, device, obs_cfg=obs_cfg)
