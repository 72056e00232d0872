"""The per-segment spatial index of a scene and the numpy distances it is built with.

A :class:`Grid` covers each segment's road points and logged ego path; :func:`edge_cell_index`
lists, per cell, the road-edge segments within reach of any box in the cell, and
:func:`road_cell_index` the road points nearest to the cell's centre. Vectorised over segments,
cells and edges; the work is chunked over segments (:data:`CHUNK_PAIRS`) to bound memory.
Shapes: ``S`` segments, ``C`` cells, ``E`` road-edge segments, ``P`` road points.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from bcsac.geometry import group_starts

log = logging.getLogger(__name__)
_EPS = 1e-12

GRID_MARGIN_CELLS = 1
"""The index grid extends this many cells beyond the map and ego-log bounding box."""

CHUNK_PAIRS = 1 << 20
"""Work per chunk of the spatial index: (cell, edge) candidate pairs or (cell, point) results."""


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
