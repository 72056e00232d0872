"""Geometric checks on generated logs: box overlaps and road-edge side tests (test helpers)."""

from __future__ import annotations

import numpy as np

from bcsac.schema import MapFeatureType, RawLog, RawMap

__all__ = ["box_corners", "boxes_overlap", "edge_segments", "signed_edge_distance", "frame_view"]


def box_corners(
    x: np.ndarray, y: np.ndarray, heading: np.ndarray, length: np.ndarray, width: np.ndarray
) -> np.ndarray:
    """(n, 4, 2) corners of oriented boxes, counter-clockwise."""
    c, s = np.cos(heading), np.sin(heading)
    hl, hw = 0.5 * length, 0.5 * width
    local = np.stack(
        [
            np.stack([hl, hw], -1),
            np.stack([-hl, hw], -1),
            np.stack([-hl, -hw], -1),
            np.stack([hl, -hw], -1),
        ],
        axis=1,
    )  # (n, 4, 2)
    rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], axis=1)  # (n, 2, 2)
    return np.einsum("nij,nkj->nki", rot, local) + np.stack([x, y], -1)[:, None, :]


def boxes_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(n,) bool: separating-axis test of box pairs given as (n, 4, 2) corners each."""
    overlap = np.ones(len(a), bool)
    for box in (a, b):
        for k in (0, 1):
            axis = box[:, k + 1] - box[:, k]
            axis = np.stack([-axis[:, 1], axis[:, 0]], -1)
            pa = np.einsum("nkj,nj->nk", a, axis)
            pb = np.einsum("nkj,nj->nk", b, axis)
            overlap &= (pa.max(1) > pb.min(1)) & (pb.max(1) > pa.min(1))
    return overlap


def edge_segments(m: RawMap) -> tuple[np.ndarray, np.ndarray]:
    """(S, 2) start and end points of every road-edge segment."""
    starts, ends = [], []
    for f in np.flatnonzero(m.feature_type == MapFeatureType.ROAD_EDGE):
        pts = m.points_xy[m.offsets[f] : m.offsets[f + 1]]
        starts.append(pts[:-1])
        ends.append(pts[1:])
    return np.concatenate(starts), np.concatenate(ends)


def signed_edge_distance(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(n,) distance of points to the nearest edge segment, positive on its left (drivable)."""
    out = np.empty(len(points))
    for lo in range(0, len(points), 512):
        p = points[lo : lo + 512, None, :]
        ab = b - a
        u = np.clip(np.einsum("nsj,sj->ns", p - a, ab) / np.einsum("sj,sj->s", ab, ab), 0, 1)
        near = a + u[..., None] * ab
        dist = np.linalg.norm(p - near, axis=-1)
        best = np.argmin(dist, axis=1)
        rows = np.arange(len(best))
        rel = p[:, 0, :] - a[best]
        cross = ab[best, 0] * rel[:, 1] - ab[best, 1] * rel[:, 0]
        out[lo : lo + 512] = np.where(cross >= 0, 1.0, -1.0) * dist[rows, best]
    return out


def frame_view(log: RawLog) -> dict[str, np.ndarray]:
    """Per-observation arrays plus each observation's box size and type."""
    tr = log.tracks
    k = tr.track_index
    return dict(
        t=tr.time_ns,
        x=tr.x_m,
        y=tr.y_m,
        h=tr.heading_rad,
        vx=tr.vx_mps,
        vy=tr.vy_mps,
        length=tr.length_m[k].astype(np.float64),
        width=tr.width_m[k].astype(np.float64),
        type=tr.track_type[k],
        ego=tr.is_ego[k],
        track=k,
    )
