"""The simulator's geometry in torch: oriented boxes, segment distances, signed distance to the road
edges (full scan or through the per-segment grid index) and arc length along the route.

Every function takes tensors with arbitrary leading batch dims (``...``) unless a docstring says
(B, N, ...), runs on the inputs' device and dtype, and never loops in Python over segments,
agents, corners or edges. Distances are metres. docs/metrics.md defines the conventions.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:
    from bcsac.sim.scene import Scene

OVERLAP_TOL_M = 1e-6
"""Two boxes overlap only when they interpenetrate by more than this on every separating axis:
boxes that touch (share an edge or a corner, gap 0) do not overlap. Where the rounding of the
corners is coarser (float32 far from the origin) the tolerance grows to
``OVERLAP_ULPS * eps(dtype) * max |coordinate|`` (0.3 mm at 150 m in float32)."""
OVERLAP_ULPS = 16.0
"""Multiple of the corners' rounding (see :data:`OVERLAP_TOL_M`)."""
TIE_TOL_M = 1e-4
"""Road-edge segments this close to the nearest distance count as equally near when choosing
which one gives the sign (see :func:`signed_distance_to_edges`)."""


def _cross(u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """z of the 2-D cross product: (..., 2), (..., 2) -> (...)."""
    return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]


def _tiny(t: torch.Tensor) -> float:
    return float(torch.finfo(t.dtype).tiny)


def box_corners(xy: torch.Tensor, heading_rad: torch.Tensor, size_m: torch.Tensor) -> torch.Tensor:
    """Corners of oriented boxes: centre (..., 2), heading (...), (length, width) (..., 2) ->
    (..., 4, 2) in the order of :func:`bcsac.dynamics.corners` (front-left, front-right,
    rear-right, rear-left). The inputs broadcast against each other."""
    half_l, half_w = (0.5 * size_m).unbind(-1)
    # body-frame offsets (..., 4) built on the device (no host constant to copy every step)
    off_x = torch.stack([half_l, half_l, -half_l, -half_l], -1)
    off_y = torch.stack([half_w, -half_w, -half_w, half_w], -1)
    c = torch.cos(heading_rad)[..., None]
    s = torch.sin(heading_rad)[..., None]
    x = xy[..., None, 0] + c * off_x - s * off_y
    y = xy[..., None, 1] + s * off_x + c * off_y
    return torch.stack([x, y], dim=-1)


def _box_axes(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """The 4 candidate separating axes (unit edge directions) of two boxes: (..., 4, 2)."""
    a, b = torch.broadcast_tensors(a, b)
    axes = torch.stack(
        [
            a[..., 1, :] - a[..., 0, :],
            a[..., 2, :] - a[..., 1, :],
            b[..., 1, :] - b[..., 0, :],
            b[..., 2, :] - b[..., 1, :],
        ],
        dim=-2,
    )
    return axes / axes.norm(dim=-1, keepdim=True).clamp_min(_tiny(axes))


def box_penetration_m(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Separating-axis depth of two rectangles' corners (..., 4, 2) -> (...): the smallest overlap
    of their projections over the 4 edge normals; <= 0 means some axis separates them.
    Projections are taken relative to a's first corner, so their rounding is that of the boxes'
    size and gap, not of their distance from the origin."""
    axes = _box_axes(a, b)  # (..., 4 axes, 2)
    ref = a[..., :1, :]
    pa = torch.einsum("...cd,...kd->...kc", a - ref, axes)  # (..., 4 axes, 4 corners)
    pb = torch.einsum("...cd,...kd->...kc", b - ref, axes)
    depth = torch.minimum(pa.amax(-1) - pb.amin(-1), pb.amax(-1) - pa.amin(-1))
    return depth.amin(-1)


def boxes_overlap(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Whether two oriented rectangles (..., 4, 2) (broadcasting) interpenetrate -> bool (...).

    Separating-axis test over the 4 edge normals. Strict with a tolerance: the boxes overlap only
    when their projections overlap by more than :data:`OVERLAP_TOL_M` on every axis, so boxes that
    touch (gap 0, sharing an edge or a corner) do not overlap; in float32 far from the origin the
    tolerance follows the rounding of the corners. Zero-size boxes never overlap."""
    scale = torch.maximum(a.abs().amax((-2, -1)), b.abs().amax((-2, -1)))
    tol = (OVERLAP_ULPS * torch.finfo(a.dtype).eps * scale).clamp_min(OVERLAP_TOL_M)
    return box_penetration_m(a, b) > tol


def _closest_on_segment(
    p: torch.Tensor, a: torch.Tensor, b: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Closest point on segment ab to p and its parameter t in [0, 1]: (..., 2) -> (..., 2), (...).
    At t = 0 or 1 the endpoint itself is returned (bit-identical for segments sharing it)."""
    d = b - a
    t = ((p - a) * d).sum(-1) / (d * d).sum(-1).clamp_min(_tiny(d))
    t = t.clamp(0.0, 1.0)
    # from the nearer end, so t = 0 gives a and t = 1 gives b bit for bit
    closest = torch.where((t < 0.5)[..., None], a + t[..., None] * d, b - (1.0 - t)[..., None] * d)
    return closest, t


def point_segment_distance(p: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Distance from points to segments ab: (..., 2) each (broadcasting) -> (...). A degenerate
    segment (a == b) gives the distance to a."""
    closest, _ = _closest_on_segment(p, a, b)
    return (p - closest).norm(dim=-1)


def _corners_to_edges(points: torch.Tensor, box: torch.Tensor) -> torch.Tensor:
    """Smallest distance from 4 points (..., 4, 2) to the 4 edges of a box (..., 4, 2) -> (...)."""
    start = box[..., None, :, :]
    end = torch.roll(box, -1, dims=-2)[..., None, :, :]
    return point_segment_distance(points[..., :, None, :], start, end).flatten(-2).amin(-1)


def box_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Distance between the closest points of two rectangles (..., 4, 2) -> (...), 0 when they
    overlap (:func:`boxes_overlap`). For disjoint convex polygons the closest pair always has a
    vertex of one on an edge of the other, so the min over corners-vs-edges both ways is exact."""
    d = torch.minimum(_corners_to_edges(a, b), _corners_to_edges(b, a))
    return torch.where(boxes_overlap(a, b), torch.zeros_like(d), d)


def _in_frame(xy: torch.Tensor, cos_h: torch.Tensor, sin_h: torch.Tensor) -> torch.Tensor:
    """Rotate offsets (..., N, 2) into a frame with heading (cos, sin) (...,) -> (..., N, 2)."""
    c, s = cos_h[..., None], sin_h[..., None]
    return torch.stack([c * xy[..., 0] + s * xy[..., 1], c * xy[..., 1] - s * xy[..., 0]], -1)


def _corners_in_frame(
    rel_xy: torch.Tensor,
    heading_rad: torch.Tensor,
    size_m: torch.Tensor,
    frame_cos: torch.Tensor,
    frame_sin: torch.Tensor,
) -> torch.Tensor:
    """Corners (..., 4, 2) of boxes centred at ``rel_xy`` (..., 2) (relative to the frame's
    origin), in that frame."""
    zero = torch.zeros_like(rel_xy)
    return _in_frame(
        box_corners(zero, heading_rad, size_m) + rel_xy[..., None, :], frame_cos, frame_sin
    )


def box_pair(
    a_xy: torch.Tensor,
    a_heading: torch.Tensor,
    a_size: torch.Tensor,
    b_xy: torch.Tensor,
    b_heading: torch.Tensor,
    b_size: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`boxes_overlap` and :func:`box_distance` of boxes given by centre (..., 2), heading
    (...) and size (..., 2), at once and cheaply: each box's corners in the other's frame give
    the separating-axis depths (the 4 axes are the two frames' axes) and, for disjoint boxes, the
    exact distance (the nearest corner of either box to the other, as a rectangle). Centres are
    subtracted first, so the rounding is that of the boxes' gap, not of their map position.
    Returns overlap bool (...), distance (...) (0 when overlapping)."""
    rel = b_xy - a_xy
    ca, sa, cb, sb = a_heading.cos(), a_heading.sin(), b_heading.cos(), b_heading.sin()
    b_in_a = _corners_in_frame(rel, b_heading, b_size, ca, sa)  # (..., 4, 2)
    a_in_b = _corners_in_frame(-rel, a_heading, a_size, cb, sb)
    half_a, half_b = 0.5 * a_size[..., None, :], 0.5 * b_size[..., None, :]
    depth = torch.cat(
        [
            torch.minimum(
                b_in_a.amax(-2, keepdim=True) + half_a, half_a - b_in_a.amin(-2, keepdim=True)
            ),
            torch.minimum(
                a_in_b.amax(-2, keepdim=True) + half_b, half_b - a_in_b.amin(-2, keepdim=True)
            ),
        ],
        -1,
    ).amin((-2, -1))
    scale = torch.maximum(b_in_a.abs().amax((-2, -1)), a_in_b.abs().amax((-2, -1)))
    tol = (OVERLAP_ULPS * torch.finfo(rel.dtype).eps * scale).clamp_min(OVERLAP_TOL_M)
    overlap = depth > tol
    outside = torch.cat(
        [(b_in_a.abs() - half_a).clamp_min(0), (a_in_b.abs() - half_b).clamp_min(0)], -2
    )
    dist = outside.norm(dim=-1).amin(-1)
    return overlap, torch.where(overlap, torch.zeros_like(dist), dist)


def _signed_distance(
    p: torch.Tensor, edge_a: torch.Tensor, edge_b: torch.Tensor, edge_valid: torch.Tensor
) -> torch.Tensor:
    """Core of the signed distance: points (..., 1, 2) against edges (..., M, 2) (broadcasting),
    valid (..., M) -> (...). See :func:`signed_distance_to_edges` for the rule."""
    closest, _ = _closest_on_segment(p, edge_a, edge_b)
    dist = (p - closest).norm(dim=-1)
    dist = torch.where(edge_valid, dist, torch.full_like(dist, torch.inf))
    direction = edge_b - edge_a
    side = _cross(direction, p - edge_a) / direction.norm(dim=-1).clamp_min(_tiny(direction))
    nearest = dist.amin(-1, keepdim=True)
    perpendicular = side.abs() / dist.clamp_min(_tiny(dist))  # 1 when beside the segment
    tied = edge_valid & (dist <= nearest + TIE_TOL_M)
    pick = torch.where(tied, perpendicular, torch.full_like(dist, -1.0)).argmax(-1, keepdim=True)
    nearest = nearest.squeeze(-1)
    left = (side.gather(-1, pick).squeeze(-1) > 0.0) & torch.isfinite(nearest)
    return torch.where(left, -nearest, nearest)


def signed_distance_to_edges(
    points: torch.Tensor, edge_a: torch.Tensor, edge_b: torch.Tensor, edge_valid: torch.Tensor
) -> torch.Tensor:
    """Signed distance from points (B, N, 2) to the nearest valid road-edge segment
    (B, M, 2) a -> b, valid (B, M) -> (B, N): negative on the drivable side (left of the edge
    direction), positive off-road, +inf where no edge is valid.

    Sign rule: among the segments within :data:`TIE_TOL_M` of the nearest distance, the one whose
    perpendicular offset is the largest share of the distance (``|cross| / distance``, 1 for a
    point beside a segment, < 1 past its end) gives the side. When two segments meet at the
    nearest vertex this is the side of the vertex's pseudo-normal (the sum of the two unit edge
    normals), which is correct at convex and concave vertices alike."""
    return _signed_distance(
        points[..., None, :],
        edge_a[..., None, :, :],
        edge_b[..., None, :, :],
        edge_valid[..., None, :],
    )


def point_cells(
    points: torch.Tensor, grid_origin: torch.Tensor, grid_cell_m: float, grid_shape: tuple[int, int]
) -> torch.Tensor:
    """Flat grid cell i * ny + j (i along x) of points (B, N, 2), origin (B, 2) -> (B, N) int64;
    points outside the grid (and NaN) clamp to the border cell."""
    nx, ny = grid_shape
    ij = torch.floor(torch.nan_to_num(points - grid_origin[:, None, :]) / grid_cell_m)
    i = ij[..., 0].clamp(0, nx - 1).long()
    j = ij[..., 1].clamp(0, ny - 1).long()
    return i * ny + j


def gather_cell_edges(
    points: torch.Tensor,
    grid_origin: torch.Tensor,
    grid_cell_m: float,
    grid_shape: tuple[int, int],
    edge_cells: torch.Tensor,
) -> torch.Tensor:
    """Candidate road-edge indices of each point's grid cell: points (B, N, 2), edge_cells
    (B, C, M) -> (B, N, M) int64, -1 padding kept (see :func:`point_cells` for the cell)."""
    cell = point_cells(points, grid_origin, grid_cell_m, grid_shape)
    index = cell[..., None].expand(-1, -1, edge_cells.shape[-1])
    return edge_cells.gather(1, index)


def signed_distance_indexed(
    points: torch.Tensor,
    edge_a: torch.Tensor,
    edge_b: torch.Tensor,
    edge_valid: torch.Tensor,
    grid_origin: torch.Tensor,
    grid_cell_m: float,
    grid_shape: tuple[int, int],
    edge_cells: torch.Tensor,
) -> torch.Tensor:
    """:func:`signed_distance_to_edges` over only the edges listed for each point's grid cell:
    points (B, N, 2), edges (B, E, 2), valid (B, E), edge_cells (B, C, M) -> (B, N). Equals the
    full scan whenever the point's nearest edge is in its cell's list (the scene builder lists
    every edge within ``edge_margin_m`` of a cell); +inf where the list is empty."""
    idx = gather_cell_edges(points, grid_origin, grid_cell_m, grid_shape, edge_cells)
    b, n, m = idx.shape
    flat = idx.clamp_min(0).reshape(b, n * m)
    a_g = edge_a.gather(1, flat[..., None].expand(-1, -1, 2)).reshape(b, n, m, 2)
    b_g = edge_b.gather(1, flat[..., None].expand(-1, -1, 2)).reshape(b, n, m, 2)
    valid = edge_valid.gather(1, flat).reshape(b, n, m) & (idx >= 0)
    return _signed_distance(points[..., None, :], a_g, b_g, valid)


@dataclass(frozen=True)
class RoadEdges:
    """The road edges of B segments, with or without the grid index (``edge_cells`` None: every
    distance scans all edges)."""

    edge_a: torch.Tensor
    """(B, E, 2) segment starts (drivable surface on the left)."""
    edge_b: torch.Tensor
    """(B, E, 2) segment ends."""
    edge_valid: torch.Tensor
    """(B, E) bool."""
    grid_origin: torch.Tensor | None = None
    """(B, 2) lower-left corner of the index grid."""
    grid_cell_m: float = 0.0
    grid_shape: tuple[int, int] = (0, 0)
    edge_cells: torch.Tensor | None = None
    """(B, C, M) int64 candidate edges per cell, -1 padded."""

    @classmethod
    def from_scene(cls, scene: Scene, indexed: bool = True) -> RoadEdges:
        """The edges of a :class:`bcsac.sim.scene.Scene`, through its grid index unless
        ``indexed`` is False."""
        if not indexed:
            return cls(scene.edge_a, scene.edge_b, scene.edge_valid)
        return cls(
            scene.edge_a,
            scene.edge_b,
            scene.edge_valid,
            scene.grid_origin,
            scene.grid_cell_m,
            scene.grid_shape,
            scene.edge_cells,
        )

    def signed_distance(self, points: torch.Tensor) -> torch.Tensor:
        """Signed distance of points (B, N, 2) -> (B, N), negative on the road."""
        if self.edge_cells is None or self.grid_origin is None:
            return signed_distance_to_edges(points, self.edge_a, self.edge_b, self.edge_valid)
        return signed_distance_indexed(
            points,
            self.edge_a,
            self.edge_b,
            self.edge_valid,
            self.grid_origin,
            self.grid_cell_m,
            self.grid_shape,
            self.edge_cells,
        )


@dataclass(frozen=True)
class RouteTable:
    """A route's projection candidates, precomputed once per scene: the segments between
    consecutive valid route points, then the valid points themselves (as zero-length segments),
    (B, S = 2R - 1) each, stored as separate x / y tensors (elementwise ops only per call)."""

    start_x: torch.Tensor
    start_y: torch.Tensor
    delta_x: torch.Tensor
    delta_y: torch.Tensor
    inv_len2: torch.Tensor
    """1 / squared length (0 for a point)."""
    s_start: torch.Tensor
    """Arc length at the segment start."""
    s_delta: torch.Tensor
    """Arc length along the segment."""
    penalty: torch.Tensor
    """0 for a valid candidate, a huge squared distance for an invalid one."""
    any_valid: torch.Tensor
    """(B,) bool: the route has a valid point."""

    @classmethod
    def build(
        cls, route_xy: torch.Tensor, route_s: torch.Tensor, route_valid: torch.Tensor
    ) -> RouteTable:
        a = torch.cat([route_xy[:, :-1], route_xy], dim=1)
        b = torch.cat([route_xy[:, 1:], route_xy], dim=1)
        s_a = torch.cat([route_s[:, :-1], route_s], dim=1)
        s_b = torch.cat([route_s[:, 1:], route_s], dim=1)
        valid = torch.cat([route_valid[:, :-1] & route_valid[:, 1:], route_valid], dim=1)
        d = b - a
        len2 = (d * d).sum(-1)
        inv = torch.where(len2 > 0, 1.0 / len2.clamp_min(_tiny(len2)), torch.zeros_like(len2))
        return cls(
            a[..., 0].contiguous(),
            a[..., 1].contiguous(),
            d[..., 0].contiguous(),
            d[..., 1].contiguous(),
            inv,
            s_a,
            s_b - s_a,
            (~valid).to(a.dtype) * 1e30,
            route_valid.any(-1),
        )

    def arclength(self, xy: torch.Tensor) -> torch.Tensor:
        """(B, 2) points -> (B,) arc length of their projection (see :func:`route_arclength`)."""
        rx = xy[:, 0:1] - self.start_x
        ry = xy[:, 1:2] - self.start_y
        t = ((rx * self.delta_x + ry * self.delta_y) * self.inv_len2).clamp(0.0, 1.0)
        ox, oy = rx - t * self.delta_x, ry - t * self.delta_y
        pick = (ox * ox + oy * oy + self.penalty).argmin(-1, keepdim=True)
        s = (self.s_start + t * self.s_delta).gather(-1, pick).squeeze(-1)
        return s * self.any_valid


def route_arclength(
    xy: torch.Tensor, route_xy: torch.Tensor, route_s: torch.Tensor, route_valid: torch.Tensor
) -> torch.Tensor:
    """Arc length from the route start of a point's projection on the route: xy (B, 2), route
    points (B, R, 2), their arc length (B, R), valid (B, R) -> (B,).

    The projection is the nearest point over the segments between consecutive valid route points
    (index i and i + 1 both valid) and the valid points themselves (so a one-point route
    projects onto that point); its arc length is interpolated linearly in ``route_s``. A route
    with no valid point gives 0. Ties (a route passing the point twice) take the first segment.
    Callers that project every step build a :class:`RouteTable` once instead."""
    return RouteTable.build(route_xy, route_s, route_valid).arclength(xy)
