"""The simulator's torch geometry against hand-built cases and brute force."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from bcsac.dynamics import corners
from bcsac.sim.geometry import (
    RoadEdges,
    box_corners,
    box_distance,
    boxes_overlap,
    gather_cell_edges,
    point_segment_distance,
    route_arclength,
    signed_distance_indexed,
    signed_distance_to_edges,
)

F64 = torch.float64


def t64(x: object) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x, dtype=np.float64))


def box(x: float, y: float, heading: float, length: float = 4.0, width: float = 2.0):
    return box_corners(t64([x, y]), t64(heading), t64([length, width]))


def polyline_edges(vertices: np.ndarray, closed: bool = False) -> tuple[torch.Tensor, ...]:
    """(1, M, 2) starts and ends and (1, M) valid of a polyline (closed: back to the start)."""
    v = np.asarray(vertices, dtype=np.float64)
    a, b = v[:-1], v[1:]
    if closed:
        a, b = v, np.roll(v, -1, axis=0)
    return t64(a)[None], t64(b)[None], torch.ones(1, len(a), dtype=torch.bool)


def inside_polygon(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """(N,) bool by the crossing number (brute-force reference)."""
    x, y = points[:, None, 0], points[:, None, 1]
    ax, ay = poly[None, :, 0], poly[None, :, 1]
    bx, by = np.roll(poly, -1, 0)[None, :, 0], np.roll(poly, -1, 0)[None, :, 1]
    straddle = (ay > y) != (by > y)
    x_cross = ax + (y - ay) * (bx - ax) / np.where(by == ay, 1.0, by - ay)
    return ((straddle & (x < x_cross)).sum(1) % 2) == 1


def boundary_samples(c: np.ndarray, n: int) -> np.ndarray:
    """(4 n, 2) points along the 4 edges of a box's corners (4, 2)."""
    s = np.linspace(0.0, 1.0, n, endpoint=False)[:, None]
    return np.concatenate([c[k] + s * (c[(k + 1) % 4] - c[k]) for k in range(4)])


def test_box_corners_equal_numpy() -> None:
    rng = np.random.default_rng(0)
    x, y, h = rng.normal(size=(3, 2, 5)) * [[[50]], [[50]], [[3]]]
    length, width = rng.uniform(1, 6, size=(2, 2, 5))
    ref = corners(x, y, h, length, width)
    got = box_corners(t64(np.stack([x, y], -1)), t64(h), t64(np.stack([length, width], -1)))
    assert got.shape == (2, 5, 4, 2) and got.dtype == F64
    np.testing.assert_allclose(got.numpy(), ref, atol=1e-12)


def test_box_corners_broadcast_one_size_for_all() -> None:
    got = box_corners(torch.zeros(3, 7, 2), torch.zeros(3, 7), torch.tensor([4.0, 2.0]))
    assert got.shape == (3, 7, 4, 2)
    np.testing.assert_allclose(got[0, 0].numpy(), [[2, 1], [2, -1], [-2, -1], [-2, 1]])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize(
    "direction, extent",
    [((1.0, 0.0), 4.0), ((0.0, 1.0), 2.0), ((4.0, 2.0), 1.0)],  # share an edge, an edge, a corner
)
def test_touching_rotated_boxes_do_not_overlap(
    dtype: torch.dtype, direction: tuple[float, float], extent: float
) -> None:
    """Two 4 x 2 boxes rotated 30 deg, moved along a's body axis (or its diagonal) to exactly
    touching, then 1 cm closer (overlap) and 1 cm farther (a 1 cm gap)."""
    heading = math.radians(30.0)
    u = np.array(direction) / np.hypot(*direction)
    rot = np.array(
        [[math.cos(heading), -math.sin(heading)], [math.sin(heading), math.cos(heading)]]
    )
    full = extent * np.hypot(*direction)  # centre distance at contact along the body axis
    size = torch.tensor([4.0, 2.0], dtype=dtype)
    a = box_corners(torch.zeros(2, dtype=dtype), torch.tensor(heading, dtype=dtype), size)
    tol = 1e-9 if dtype == F64 else 2e-6
    for delta, overlap in [(0.0, False), (-0.01, True), (0.01, False)]:
        centre = torch.tensor(rot @ (u * (full + delta)), dtype=dtype)
        b = box_corners(centre, torch.tensor(heading, dtype=dtype), size)
        assert bool(boxes_overlap(a, b)) is overlap, delta
        assert bool(boxes_overlap(b, a)) is overlap, delta
        gap = max(delta, 0.0)  # along the axis (or diagonal) the gap is the move itself
        assert float(box_distance(a, b)) == pytest.approx(gap, abs=tol), delta


def test_touching_in_float32_far_from_the_origin() -> None:
    """At 100-200 m float32 rounds corners by ~1e-5 m: touching still is not overlapping, 1 cm
    closer still is."""
    heading = torch.tensor(math.radians(30.0))
    u = torch.stack([torch.cos(heading), torch.sin(heading)])
    centre = torch.stack([torch.linspace(100, 200, 500), torch.linspace(-150, 80, 500)], -1)
    size = torch.tensor([4.0, 2.0])
    a = box_corners(centre, heading, size)
    assert not boxes_overlap(a, box_corners(centre + 4.0 * u, heading, size)).any()
    assert boxes_overlap(a, box_corners(centre + 3.99 * u, heading, size)).all()
    gap = box_distance(a, box_corners(centre + 4.01 * u, heading, size))
    torch.testing.assert_close(gap, torch.full_like(gap, 0.01), rtol=0, atol=1e-4)


def test_contained_and_identical_boxes_overlap() -> None:
    assert bool(boxes_overlap(box(0, 0, 0.3), box(0, 0, 0.3)))
    assert bool(boxes_overlap(box(0, 0, 0.3), box(0.2, 0.1, 1.0, 1.0, 0.5)))
    assert float(box_distance(box(0, 0, 0.3), box(0.2, 0.1, 1.0, 1.0, 0.5))) == 0.0
    assert not bool(boxes_overlap(box(0, 0, 0.0), box(0, 0, 0.0, 0.0, 0.0)))  # zero-size box


def test_box_distance_matches_brute_force() -> None:
    rng = np.random.default_rng(1)
    n_pairs, n = 80, 150
    centres = rng.uniform(-6, 6, size=(n_pairs, 2, 2))
    centres[:, 0] = 0.0
    heading = rng.uniform(-np.pi, np.pi, size=(n_pairs, 2))
    size = rng.uniform([1.0, 0.5], [6.0, 2.5], size=(n_pairs, 2, 2))
    c = box_corners(t64(centres), t64(heading), t64(size))  # (P, 2, 4, 2)
    exact = box_distance(c[:, 0], c[:, 1]).numpy()
    overlap = boxes_overlap(c[:, 0], c[:, 1]).numpy()
    assert 10 < overlap.sum() < n_pairs - 10  # both kinds are tested
    for k in range(n_pairs):
        pa, pb = boundary_samples(c[k, 0].numpy(), n), boundary_samples(c[k, 1].numpy(), n)
        sampled = np.sqrt(((pa[:, None] - pb[None]) ** 2).sum(-1)).min()
        spacing = 2 * size[k].max() / n
        if overlap[k]:
            assert exact[k] == 0.0
            grid = rng.uniform(size=(4000, 2)) - 0.5
            inner = (
                grid
                @ np.diag(size[k, 0])
                @ np.array(
                    [
                        [np.cos(heading[k, 0]), np.sin(heading[k, 0])],
                        [-np.sin(heading[k, 0]), np.cos(heading[k, 0])],
                    ]
                )
                + centres[k, 0]
            )
            assert inside_polygon(inner, c[k, 1].numpy()).any() or sampled < spacing
        else:
            assert exact[k] <= sampled + 1e-9
            assert sampled - exact[k] <= spacing
            assert not inside_polygon(pa, c[k, 1].numpy()).any() or exact[k] < 1e-6


def test_point_segment_distance() -> None:
    p = t64([[0.0, 1.0], [-3.0, 0.0], [14.0, 3.0], [1.0, 1.0]])
    a = t64([[-1.0, 0.0], [0.0, 0.0], [0.0, 0.0], [2.0, 2.0]])
    b = t64([[1.0, 0.0], [10.0, 0.0], [10.0, 0.0], [2.0, 2.0]])  # last one degenerate
    got = point_segment_distance(p, a, b).numpy()
    np.testing.assert_allclose(got, [1.0, 3.0, 5.0, np.sqrt(2.0)])


SQUARE = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])  # counter-clockwise


def test_signed_distance_ccw_square() -> None:
    a, b, valid = polyline_edges(SQUARE, closed=True)
    pts = t64([[5, 5], [5, 1], [1, 1], [9.5, 9.0], [5, -2], [-1, 5], [12, 12], [13, -4], [10, 5]])
    got = signed_distance_to_edges(pts[None], a, b, valid)[0].numpy()
    want = [-5, -1, -1, -0.5, 2, 1, np.sqrt(8), 5, 0]
    np.testing.assert_allclose(got, want, atol=1e-12)
    # the reversed (clockwise) boundary has the drivable surface outside
    rev = signed_distance_to_edges(pts[None], b.flip(1), a.flip(1), valid)[0].numpy()
    np.testing.assert_allclose(rev[:-1], -np.array(want[:-1]), atol=1e-12)


def test_signed_distance_at_a_sharp_convex_vertex() -> None:
    """A 135 deg left turn: past the vertex the first segment alone would say 'on the road'."""
    v = np.array([10.0, 0.0])
    turn = np.radians(135.0)
    a, b, valid = polyline_edges([[0.0, 0.0], v, v + 8 * np.array([np.cos(turn), np.sin(turn)])])
    w = np.array([[0.5, 0.1], [0.6, 0.3], [-1.0, 0.2]])  # from the vertex
    got = signed_distance_to_edges(t64(v + w)[None], a, b, valid)[0].numpy()
    # the first two are in the vertex's wedge (off-road), the last beside segment 1, inside
    np.testing.assert_allclose(got[:2], np.hypot(w[:2, 0], w[:2, 1]), atol=1e-12)
    assert got[2] == pytest.approx(-0.2)
    # listing the second segment first changes nothing
    got2 = signed_distance_to_edges(t64(v + w)[None], a.flip(1), b.flip(1), valid)[0].numpy()
    np.testing.assert_allclose(got2, got)


def test_signed_distance_at_a_concave_vertex() -> None:
    """A right turn: the drivable surface wraps around the vertex (a reflex corner)."""
    a, b, valid = polyline_edges([[0.0, 0.0], [10.0, 0.0], [10.0, -10.0]])
    pts = t64([[11.0, 1.0], [10.5, 3.0], [12.0, 0.2], [9.0, -1.0], [9.5, -0.2]])
    got = signed_distance_to_edges(pts[None], a, b, valid)[0].numpy()
    np.testing.assert_allclose(got, [-np.sqrt(2), -np.hypot(0.5, 3), -np.hypot(2, 0.2), 1, 0.2])


def test_signed_distance_star_polygon_brute_force() -> None:
    """A random star-shaped CCW polygon (convex and reflex vertices): sign = inside test, size =
    distance to the boundary, for points all around, including near the vertices."""
    rng = np.random.default_rng(2)
    angle = np.sort(rng.uniform(0, 2 * np.pi, 14))
    radius = rng.uniform(5, 15, 14)
    poly = np.stack([radius * np.cos(angle), radius * np.sin(angle)], -1)
    around = np.repeat(poly, 40, 0) + rng.normal(scale=0.7, size=(14 * 40, 2))
    pts = np.concatenate([rng.uniform(-18, 18, size=(2000, 2)), around])
    a, b, valid = polyline_edges(poly, closed=True)
    got = signed_distance_to_edges(t64(pts)[None], a, b, valid)[0].numpy()
    dist = point_segment_distance(t64(pts)[:, None], a[0][None], b[0][None]).amin(-1).numpy()
    inside = inside_polygon(pts, poly)
    clear = dist > 1e-6
    np.testing.assert_array_equal((got < 0)[clear], inside[clear])
    np.testing.assert_allclose(np.abs(got), dist, atol=1e-12)


def test_signed_distance_invalid_edges_and_batches() -> None:
    a, b, valid = polyline_edges(SQUARE, closed=True)
    a2, b2 = torch.cat([a, a + 100.0]), torch.cat([b, b + 100.0])
    valid2 = torch.cat([valid, valid])
    valid2[1, 0] = False  # drop the bottom edge of the second segment's square
    pts = t64([[[5.0, 1.0], [5.0, -3.0]], [[105.0, 101.0], [115.0, 97.0]]])
    got = signed_distance_to_edges(pts, a2, b2, valid2).numpy()
    np.testing.assert_allclose(got, [[-1, 3], [-5, np.hypot(5, 3)]])
    # without its bottom edge the square is an open U: below it, between the walls, is inside
    below = signed_distance_to_edges(t64([[[5.0, -3.0]], [[105.0, 97.0]]]), a2, b2, valid2)
    np.testing.assert_allclose(below.numpy(), [[3.0], [-np.hypot(5, 3)]])
    none = signed_distance_to_edges(pts, a2, b2, torch.zeros_like(valid2))
    assert torch.isinf(none).all() and (none > 0).all()


def test_gather_cell_edges() -> None:
    cells = torch.arange(6 * 3).reshape(1, 6, 3) - 1  # cell c lists 3c-1, 3c, 3c+1 (-1 at c=0)
    origin = t64([[-10.0, 0.0]])
    pts = t64([[[-9.0, 1.0], [-9.0, 11.0], [5.0, 3.0], [25.0, 25.0], [-50.0, 15.0]]])
    got = gather_cell_edges(pts, origin, 10.0, (3, 2), cells)
    assert got.dtype == torch.int64 and got.shape == (1, 5, 3)
    flat = torch.tensor([0, 1, 1 * 2 + 0, 2 * 2 + 1, 0 * 2 + 1])  # i * ny + j, clamped
    torch.testing.assert_close(got[0], cells[0, flat])


def random_map(rng: np.random.Generator, segments: int, edges: int):
    """Random short road-edge segments per batch row, and brute-force cell lists."""
    start = rng.uniform(0, 100, size=(segments, edges, 2))
    end = start + rng.normal(scale=4.0, size=start.shape)
    valid = rng.uniform(size=(segments, edges)) > 0.2
    origin, cell_m, shape, margin = np.zeros((segments, 2)), 10.0, (10, 10), 15.0
    i, j = np.meshgrid(np.arange(10), np.arange(10), indexing="ij")
    centre = (np.stack([i.ravel(), j.ravel()], -1) + 0.5) * cell_m  # (C, 2), flat i * ny + j
    d = point_segment_distance(
        t64(centre)[None, :, None], t64(start)[:, None], t64(end)[:, None]
    ).numpy()  # (B, C, E)
    d[~np.broadcast_to(valid[:, None], d.shape)] = np.inf
    near = d <= margin + cell_m / np.sqrt(2)  # every edge within margin of some cell point
    m = int(near.sum(-1).max())
    order = np.argsort(np.where(near, d, np.inf), -1, kind="stable")[..., :m]
    cells = np.where(np.take_along_axis(near, order, -1), order, -1)
    return (
        t64(start),
        t64(end),
        torch.as_tensor(valid),
        t64(origin),
        cell_m,
        shape,
        torch.as_tensor(cells),
        margin,
    )


def test_indexed_equals_full_scan_on_a_random_map() -> None:
    rng = np.random.default_rng(3)
    start, end, valid, origin, cell_m, shape, cells, margin = random_map(rng, 3, 120)
    pts = t64(rng.uniform(0, 100, size=(3, 500, 2)))
    full = signed_distance_to_edges(pts, start, end, valid)
    indexed = signed_distance_indexed(pts, start, end, valid, origin, cell_m, shape, cells)
    near = full.abs() <= margin
    assert near.float().mean() > 0.9
    torch.testing.assert_close(indexed[near], full[near], rtol=0, atol=0)
    edges = RoadEdges(start, end, valid, origin, cell_m, shape, cells)
    torch.testing.assert_close(edges.signed_distance(pts), indexed)
    torch.testing.assert_close(RoadEdges(start, end, valid).signed_distance(pts), full)


def test_indexed_empty_cell_is_offroad() -> None:
    a, b, valid = polyline_edges(SQUARE, closed=True)
    cells = torch.full((1, 4, 2), -1, dtype=torch.int64)
    cells[0, 0] = torch.tensor([0, 3])  # only cell (0, 0) lists edges
    got = signed_distance_indexed(
        t64([[[2.0, 3.0], [8.0, 8.0]]]), a, b, valid, t64([[0.0, 0.0]]), 5.0, (2, 2), cells
    )
    assert float(got[0, 0]) == -2.0 and float(got[0, 1]) == math.inf


def l_route(pad: int = 3) -> tuple[torch.Tensor, ...]:
    """(10, 0) east then (10, 10) north, 1 m spacing, with ``pad`` invalid points at (5, 1)."""
    east = np.stack([np.arange(0, 10.0), np.zeros(10)], -1)
    north = np.stack([np.full(11, 10.0), np.arange(0, 11.0)], -1)
    xy = np.concatenate([east, north, np.tile([[5.0, 1.0]], (pad, 1))])
    s = np.concatenate([np.arange(21.0), np.zeros(pad)])
    valid = np.arange(21 + pad) < 21
    return t64(xy)[None], t64(s)[None], torch.as_tensor(valid)[None]


def test_route_arclength_on_an_l_shaped_route() -> None:
    route_xy, route_s, route_valid = l_route()
    pts = t64([[5.0, 1.0], [11.0, 3.0], [12.0, -2.0], [-3.0, 0.5], [10.0, 15.0], [9.6, 0.3]])
    n = pts.shape[0]
    got = route_arclength(
        pts, route_xy.expand(n, -1, -1), route_s.expand(n, -1), route_valid.expand(n, -1)
    )
    np.testing.assert_allclose(got.numpy(), [5.0, 13.0, 10.0, 0.0, 20.0, 9.6], atol=1e-12)


def test_route_arclength_short_routes() -> None:
    route_xy, route_s, route_valid = l_route()
    one = torch.zeros_like(route_valid)
    one[0, 4] = True  # a single valid point: its arc length
    assert float(route_arclength(t64([[50.0, 50.0]]), route_xy, route_s, one)[0]) == 4.0
    none = route_arclength(t64([[50.0, 50.0]]), route_xy, route_s, torch.zeros_like(one))
    assert float(none[0]) == 0.0


def test_float32_and_device_follow_the_inputs() -> None:
    """Nothing is pinned to the CPU or to float64: run everything on the 'meta' device (shapes
    and dtypes only), which fails on any tensor made elsewhere or read back to Python."""
    for device, dtype in [(torch.device("cpu"), torch.float32), (torch.device("meta"), F64)]:
        xy = torch.zeros(2, 3, 2, dtype=dtype, device=device)
        h = torch.zeros(2, 3, dtype=dtype, device=device)
        c = box_corners(xy, h, torch.ones(2, 3, 2, dtype=dtype, device=device))
        assert c.device == device and c.dtype == dtype
        assert box_distance(c[:, :1], c[:, 1:]).device == device
        assert boxes_overlap(c[:, :1], c[:, 1:]).dtype == torch.bool
        valid = torch.ones(2, 5, dtype=torch.bool, device=device)
        ea = torch.zeros(2, 5, 2, dtype=dtype, device=device)
        d = signed_distance_to_edges(xy, ea, ea + 1, valid)
        assert d.shape == (2, 3) and d.device == device and d.dtype == dtype
        cells = torch.zeros(2, 4, 3, dtype=torch.int64, device=device)
        origin = torch.zeros(2, 2, dtype=dtype, device=device)
        di = signed_distance_indexed(xy, ea, ea + 1, valid, origin, 1.0, (2, 2), cells)
        assert di.shape == (2, 3) and di.device == device and di.dtype == dtype
        s = route_arclength(xy[:, 0], ea, h.new_zeros(2, 5), valid)
        assert s.shape == (2,) and s.device == device and s.dtype == dtype


def test_box_pair_equals_box_overlap_and_distance() -> None:
    """The two-frame shortcut used per step agrees with the corner-based reference."""
    from bcsac.sim.geometry import box_pair

    g = torch.Generator().manual_seed(11)
    n = 4000
    a_xy = torch.randn(n, 2, generator=g, dtype=torch.float64) * 100
    b_xy = a_xy + torch.randn(n, 2, generator=g, dtype=torch.float64) * 4
    a_h, b_h = (torch.rand(2, n, generator=g, dtype=torch.float64) - 0.5) * 8
    a_sz = torch.rand(n, 2, generator=g, dtype=torch.float64) * 4 + 0.5
    b_sz = torch.rand(n, 2, generator=g, dtype=torch.float64) * 4 + 0.5
    overlap, dist = box_pair(a_xy, a_h, a_sz, b_xy, b_h, b_sz)
    ca, cb = box_corners(a_xy, a_h, a_sz), box_corners(b_xy, b_h, b_sz)
    assert overlap.any() and not overlap.all()
    assert torch.equal(overlap, boxes_overlap(ca, cb))
    torch.testing.assert_close(dist, box_distance(ca, cb), rtol=0, atol=1e-9)
