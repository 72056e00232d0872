"""The road network: a two-way ring road with rounded corners, crossed by straight two-way roads.

Every road has two carriageways (one per direction), each a reference curve along the road's
centre line with, to its right: ``lanes_per_direction`` driving lanes, a bike lane, a parking strip,
then the road edge and a sidewalk. Roads meet at right angles at signalised intersections; the
sidewalks continue across the other road as crosswalks.

Carriageways: 0 ring counter-clockwise, 1 ring clockwise, 2 x-road eastbound, 3 x-road westbound,
4 y-road northbound, 5 y-road southbound (the straight ones only when ``cross_roads`` asks).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from bcsac.errors import ConfigError
from bcsac.synth.config import SynthConfig
from bcsac.synth.geometry import CurveSet, chain, reverse_chain, round_rect_sdf

__all__ = ["World", "SortedTable", "build_world", "Layout", "layout_of", "road_distance"]

_KEY = 1.0e5
_LAT_ACCEL_MPS2 = 2.0
"""Lateral acceleration the speed profiles allow in curves."""
_ANTICIPATION_DECEL_MPS2 = 1.5
"""Deceleration the speed profiles use to slow down before curves."""
PROFILE_STEP_M = 1.0
"""Grid spacing of the lane speed profiles."""
WALK_LANE_M = 0.65
"""Spacing of the pedestrian lanes on a sidewalk (pedestrian boxes are 0.6 m)."""


@dataclass(frozen=True)
class Layout:
    """Cross-section and extent of the roads (the geometric part of :class:`SynthConfig`)."""

    n_lanes: int
    lane_w: float
    bike_w: float
    park_w: float
    walk_w: float
    ring_x: float
    ring_y: float
    ring_r: float
    cross_roads: int
    overhang: float

    @property
    def half_width_m(self) -> float:
        """Distance from a road's centre line to its edges."""
        return self.n_lanes * self.lane_w + self.bike_w + self.park_w

    @property
    def x_end_m(self) -> float:
        return self.ring_x + self.half_width_m + self.overhang

    @property
    def y_end_m(self) -> float:
        return self.ring_y + self.half_width_m + self.overhang

    def lane_d(self, lane: np.ndarray | int) -> np.ndarray:
        """Lateral offset of lane centres; lane ``n_lanes`` is the bike lane."""
        lane = np.asarray(lane)
        return np.where(
            lane < self.n_lanes,
            (lane + 0.5) * self.lane_w,
            self.n_lanes * self.lane_w + 0.5 * self.bike_w,
        )

    @property
    def park_d_m(self) -> float:
        return self.n_lanes * self.lane_w + self.bike_w + 0.5 * self.park_w

    @property
    def walk_d_m(self) -> float:
        return self.half_width_m + 0.5 * self.walk_w

    @property
    def n_walk_lanes(self) -> int:
        """Pedestrian "lanes" across a sidewalk (so pedestrians can follow without overlapping)."""
        return max(3, int(self.walk_w / WALK_LANE_M))

    def walk_lane_d(self, lane: np.ndarray) -> np.ndarray:
        """Lateral offset of pedestrian lane centres (lane 0 at the kerb)."""
        return self.walk_d_m + (np.asarray(lane) - 0.5 * (self.n_walk_lanes - 1)) * WALK_LANE_M


def layout_of(cfg: SynthConfig) -> Layout:
    """The :class:`Layout` a config describes."""
    if cfg.cross_roads not in (0, 1, 2):
        raise ConfigError(f"cross_roads must be 0, 1 or 2, got {cfg.cross_roads}")
    if cfg.lanes_per_direction < 1:
        raise ConfigError("lanes_per_direction must be >= 1")
    return Layout(
        n_lanes=cfg.lanes_per_direction,
        lane_w=cfg.lane_width_m,
        bike_w=cfg.bike_lane_width_m,
        park_w=cfg.parking_width_m,
        walk_w=cfg.sidewalk_width_m,
        ring_x=cfg.ring_half_x_m,
        ring_y=cfg.ring_half_y_m,
        ring_r=cfg.ring_corner_radius_m,
        cross_roads=cfg.cross_roads,
        overhang=cfg.cross_road_overhang_m,
    )


def road_distance(lay: Layout, road: int, xy: np.ndarray) -> np.ndarray:
    """(n,) distance of (n, 2) points to road ``road``'s centre line (``inf`` beyond its ends)."""
    if road == 0:
        return np.abs(round_rect_sdf(xy, lay.ring_x, lay.ring_y, lay.ring_r))
    if road == 1:
        along, across, end = xy[:, 0], xy[:, 1], lay.x_end_m
    else:
        along, across, end = xy[:, 1], xy[:, 0], lay.y_end_m
    return np.where(np.abs(along) <= end, np.abs(across), np.inf)


@dataclass(frozen=True)
class SortedTable:
    """Points ``(curve, s)`` sorted per curve, for next/previous queries that wrap on closed curves.

    ``R`` rows; row ``i`` is at arc length ``s_m[i]`` of curve ``curve[i]``.
    """

    curve: np.ndarray
    """(R,) int64, sorted with ``s_m``."""
    s_m: np.ndarray
    """(R,) float64."""
    key: np.ndarray
    """(R,) float64: ``curve * KEY + s``, ascending."""
    first: np.ndarray
    """(C,) int64: first row of each curve."""
    count: np.ndarray
    """(C,) int64: rows of each curve."""
    wrap_m: np.ndarray
    """(C,) float64: curve length if closed, else ``inf``."""

    @staticmethod
    def build(
        curve: np.ndarray,
        s_m: np.ndarray,
        wrap_m: np.ndarray,
    ) -> tuple[SortedTable, np.ndarray]:
        """The table and the permutation that sorted the inputs (row ``i`` is ``order[i]``)."""
        curve = np.asarray(curve, dtype=np.int64)
        key = curve * _KEY + np.asarray(s_m, dtype=np.float64)
        order = np.argsort(key, kind="stable")
        n_curves = len(wrap_m)
        count = np.bincount(curve, minlength=n_curves).astype(np.int64)
        first = np.concatenate([[0], np.cumsum(count)[:-1]]).astype(np.int64)
        table = SortedTable(curve[order], np.asarray(s_m)[order], key[order], first, count, wrap_m)
        return table, order

    def successors(self) -> tuple[np.ndarray, np.ndarray]:
        """(R,) next row on the same curve (wrapping on closed curves, else -1) and the arc
        length from each row to it."""
        rows = np.arange(len(self.key))
        last = rows == (self.first + self.count - 1)[self.curve]
        lap = self.wrap_m[self.curve]
        closed = np.isfinite(lap)
        nxt = np.where(last, np.where(closed, self.first[self.curve], -1), rows + 1)
        s_next = np.append(self.s_m, np.nan)[nxt]
        ds = np.where(last, np.where(closed, s_next + lap - self.s_m, np.inf), s_next - self.s_m)
        return nxt, ds

    def around(self, curve: np.ndarray, s_m: np.ndarray) -> tuple[np.ndarray, ...]:
        """Next row at or after ``s`` and previous row before it.

        Returns ``(next, next_s, prev, prev_s)``: row indices (-1 if none) and their arc lengths
        shifted by a lap where the query wrapped (so ``next_s >= s`` and ``prev_s < s``).
        """
        pos = np.searchsorted(self.key, curve * _KEY + s_m, side="left")
        first, count = self.first[curve], self.count[curve]
        end = first + count
        closed = np.isfinite(self.wrap_m[curve]) & (count > 0)
        lap = np.where(closed, self.wrap_m[curve], 0.0)
        nxt_in = pos < end
        nxt = np.where(nxt_in, pos, np.where(closed, first, -1))
        prv_in = pos - 1 >= first
        prv = np.where(prv_in, pos - 1, np.where(closed, end - 1, -1))
        nxt = np.where(count > 0, nxt, -1)
        prv = np.where(count > 0, prv, -1)
        s_tab = np.concatenate([self.s_m, [np.nan]])
        nxt_s = s_tab[nxt] + np.where(nxt_in, 0.0, lap)
        prv_s = s_tab[prv] - np.where(prv_in, 0.0, lap)
        return nxt, nxt_s, prv, prv_s


@dataclass(frozen=True)
class World:
    """Static road network. ``C`` carriageways, ``I`` intersections, ``A`` approaches (carriageway
    x intersection), ``X`` sidewalk crossings (crosswalks)."""

    layout: Layout
    curves: CurveSet
    """Reference curves of the carriageways."""
    cw_road: np.ndarray
    """(C,) int64: road of each carriageway (0 ring, 1 x-road, 2 y-road)."""
    cw_opposite: np.ndarray
    """(C,) int64: the other carriageway of the road (``s_opp = length - s``, ``d_opp = -d``)."""
    inter_xy: np.ndarray
    """(I, 2) float64: intersection centres."""
    inter_roads: np.ndarray
    """(I, 2) int64: (major, minor) road; phase 0 serves the major road."""
    ap_cw: np.ndarray
    """(A,) int64: carriageway of each approach."""
    ap_inter: np.ndarray
    """(A,) int64: intersection of each approach."""
    ap_phase: np.ndarray
    """(A,) int64: signal phase serving the approach (0 major, 1 minor)."""
    ap_s_x: np.ndarray
    """(A,) float64: arc length of the intersection centre."""
    ap_s_stop: np.ndarray
    """(A,) float64: arc length of the stop line."""
    ap_s_exit: np.ndarray
    """(A,) float64: arc length where the crossing road's surface ends."""
    ap_cross_cw: np.ndarray
    """(A, 2) int64: carriageways of the crossing road."""
    ap_cross_s0: np.ndarray
    """(A, 2) float64: their arc length at the intersection centre."""
    ap_cross_m: np.ndarray
    """(A, 2, 2, 2) float64: ``(s', d') = (s0', 0) + M @ (s - s_x, d)`` onto the crossing road."""
    stops: SortedTable
    """Stop lines: row ``i`` is approach ``stop_ap[i]``."""
    stop_ap: np.ndarray
    """(A,) int64."""
    ap_follow: np.ndarray
    """(A,) int64: next approach along the same carriageway (-1 at the end of an open one)."""
    ap_follow_m: np.ndarray
    """(A,) float64: arc length from this stop line to that one."""
    cr_cw: np.ndarray
    """(X,) int64: carriageway whose right sidewalk crosses another road."""
    cr_s_in: np.ndarray
    """(X,) float64: arc length where the sidewalk line enters the other road."""
    cr_s_out: np.ndarray
    """(X,) float64: ... and leaves it."""
    cr_inter: np.ndarray
    """(X,) int64: intersection of the crossing."""
    cr_phase: np.ndarray
    """(X,) int64: phase whose green gives the walk signal (the one serving the sidewalk's road)."""
    cr_cross_cw: np.ndarray
    """(X, 2) int64: carriageways of the crossed road."""
    cr_cross_s0: np.ndarray
    """(X, 2) float64: their arc length at the intersection centre."""
    cr_cross_m: np.ndarray
    """(X, 2, 2, 2) float64: ``(s', d') = (s0', 0) + M @ (s - s_mid, d)`` onto the crossed road."""
    cr_s_mid: np.ndarray
    """(X,) float64: arc length of the crossing's middle (the crossed road's centre line)."""
    crossings: SortedTable
    """Crossings by ``s_in``: row ``i`` is crossing ``crossing_row[i]``."""
    crossing_row: np.ndarray
    """(X,) int64."""
    cr_next: np.ndarray
    """(X,) int64: next crossing along the same sidewalk (increasing ``s``), -1 if none."""
    cr_next_m: np.ndarray
    """(X,) float64: ``s_in`` distance to it."""
    cr_prev: np.ndarray
    """(X,) int64: previous crossing along the same sidewalk, -1 if none."""
    cr_prev_m: np.ndarray
    """(X,) float64: ``s_in`` distance back to it."""
    profile: np.ndarray
    """(G,) float64: comfortable speed limit on a 1 m grid, all (carriageway, lane) concatenated."""
    profile_offset: np.ndarray
    """(C * (n_lanes + 1),) int64: start of each (carriageway, lane) profile (lane n: bike)."""
    lane_d_table: np.ndarray
    """(n_lanes + 1,) float64: lateral offset of each lane centre (last: bike lane)."""
    walk_group_wrap_m: np.ndarray
    """(C * n_walk_lanes,) lap length of each pedestrian-lane group."""
    kind_group_wrap_m: np.ndarray
    """(3 * (C * (n_lanes + 1) + 1),) lap length of each lane group of the combined lane table."""
    ap_box_len_m: np.ndarray
    """(A + 1,) float64: from the stop line to where the crossing road's surface ends (the extra
    last entry makes index -1, "no approach", safe)."""

    @property
    def n_cw(self) -> int:
        return int(self.cw_road.shape[0])

    def road_distance(self, road: int, xy: np.ndarray) -> np.ndarray:
        """(n,) distance of (n, 2) points to a road's centre line (``inf`` beyond its ends)."""
        return road_distance(self.layout, road, xy)

    def on_surface(self, xy: np.ndarray, margin_m: float = 0.0) -> np.ndarray:
        """(n,) bool: points at least ``margin`` inside some road's drivable surface."""
        roads = sorted(set(self.cw_road.tolist()))
        dist = np.min([self.road_distance(r, xy) for r in roads], axis=0)
        return dist <= self.layout.half_width_m - margin_m

    def speed_limit(self, cw: np.ndarray, lane: np.ndarray, s_mod: np.ndarray) -> np.ndarray:
        """Comfortable speed (curves ahead) at wrapped arc length ``s_mod`` of lane ``lane``."""
        base = self.profile_offset[cw * (self.layout.n_lanes + 1) + lane]
        return self.profile[base + np.maximum(s_mod / PROFILE_STEP_M, 0.0).astype(np.int64)]


def _ring_chain(lay: Layout) -> np.ndarray:
    a, b, r = lay.ring_x, lay.ring_y, lay.ring_r
    quarter = (0.5 * np.pi * r, 1.0 / r)
    pieces = [(2 * (b - r), 0.0), quarter, (2 * (a - r), 0.0), quarter] * 2
    return chain((a, -(b - r)), 0.5 * np.pi, pieces)


def _carriageways(lay: Layout) -> tuple[CurveSet, np.ndarray, np.ndarray]:
    ring = _ring_chain(lay)
    chains, closed, road = [ring, reverse_chain(ring)], [True, True], [0, 0]
    if lay.cross_roads >= 1:
        east = chain((-lay.x_end_m, 0.0), 0.0, [(2 * lay.x_end_m, 0.0)])
        chains += [east, reverse_chain(east)]
        closed += [False, False]
        road += [1, 1]
    if lay.cross_roads >= 2:
        north = chain((0.0, -lay.y_end_m), 0.5 * np.pi, [(2 * lay.y_end_m, 0.0)])
        chains += [north, reverse_chain(north)]
        closed += [False, False]
        road += [2, 2]
    curves = CurveSet.build(chains, closed)
    opposite = np.arange(len(chains)) ^ 1
    return curves, np.asarray(road, dtype=np.int64), opposite.astype(np.int64)


def _intersections(lay: Layout) -> tuple[np.ndarray, np.ndarray]:
    xy, roads = [], []
    if lay.cross_roads >= 1:
        xy += [(lay.ring_x, 0.0), (-lay.ring_x, 0.0)]
        roads += [(0, 1), (0, 1)]
    if lay.cross_roads >= 2:
        xy += [(0.0, lay.ring_y), (0.0, -lay.ring_y), (0.0, 0.0)]
        roads += [(0, 2), (0, 2), (1, 2)]
    xy_a = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    return xy_a, np.asarray(roads, np.int64).reshape(-1, 2)


def _cross_map(curves: CurveSet, cw: int, s_ref: float, cw2: int, s2_ref: float) -> np.ndarray:
    """(2, 2) M with ``(s', d') = (s2_ref, 0) + M @ (s - s_ref, d)`` (both curves straight)."""
    h1 = float(curves.frame(np.array(cw), np.array(s_ref))[2])
    h2 = float(curves.frame(np.array(cw2), np.array(s2_ref))[2])
    t1, n1 = np.array([np.cos(h1), np.sin(h1)]), np.array([np.sin(h1), -np.cos(h1)])
    t2, n2 = np.array([np.cos(h2), np.sin(h2)]), np.array([np.sin(h2), -np.cos(h2)])
    return np.array([[t1 @ t2, n1 @ t2], [t1 @ n2, n1 @ n2]])


_EMPTY_ROWS = dict(
    cw=(0,), inter=(0,), phase=(0,), s_x=(0,), ccw=(0, 2), cs0=(0, 2), m=(0, 2, 2, 2)
)
"""Shapes of the approach / crossing tables when there are no intersections."""


class _Town(NamedTuple):
    """The road network that the approach and crossing tables are built from."""

    lay: Layout
    curves: CurveSet
    cw_road: np.ndarray
    """(C,) road of each carriageway."""
    inter_xy: np.ndarray
    """(I, 2) intersection centres."""
    inter_roads: np.ndarray
    """(I, 2) (major, minor) road of each intersection."""


_INT_COLUMNS = ("cw", "inter", "phase", "ccw")
"""Columns of the approach / crossing tables that hold indices."""


def _add_row(rows: dict[str, list], **values: object) -> None:
    """Append one row (a value for every column) to the column lists ``rows``."""
    if values.keys() != rows.keys():
        raise ValueError(f"row has columns {sorted(values)}, table has {sorted(rows)}")
    for key, value in values.items():
        rows[key].append(value)


def _stack_rows(rows: dict[str, list]) -> dict[str, np.ndarray]:
    """Row lists to arrays (empty arrays of the right shapes when there are no rows); index
    columns as int64."""
    out = {k: np.asarray(v) if v else np.zeros(_EMPTY_ROWS.get(k, (0,))) for k, v in rows.items()}
    for key in _INT_COLUMNS:
        out[key] = out[key].astype(np.int64)
    return out


def _approach_row(curves: CurveSet, cw: int, xy: np.ndarray, crossing: np.ndarray) -> tuple:
    """``(s_x, crossing s0 (2,), maps (2, 2, 2))`` of carriageway ``cw`` at intersection ``xy``."""
    s_x = curves.project(cw, (xy[0], xy[1]))
    cs0 = [curves.project(int(c), (xy[0], xy[1])) for c in crossing]
    maps = [_cross_map(curves, cw, s_x, int(c), s) for c, s in zip(crossing, cs0, strict=True)]
    return s_x, cs0, maps


def _approaches(town: _Town) -> dict[str, np.ndarray]:
    lay, curves, cw_road, inter_xy, inter_roads = town
    rows: dict[str, list] = {k: [] for k in _EMPTY_ROWS}
    for i, (xy, roads) in enumerate(zip(inter_xy, inter_roads, strict=True)):
        for phase, road in enumerate(roads):
            crossing = np.flatnonzero(cw_road == roads[1 - phase])
            for cw in np.flatnonzero(cw_road == road).tolist():
                s_x, cs0, maps = _approach_row(curves, cw, xy, crossing)
                _add_row(rows, cw=cw, inter=i, phase=phase, s_x=s_x, ccw=crossing, cs0=cs0, m=maps)
    return _stack_rows(rows)


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Half-open index ranges ``[a, b)`` where ``mask`` is True."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(edges == 1).tolist(), np.flatnonzero(edges == -1).tolist()
    return list(zip(starts, ends, strict=True))


def _sidewalk_crossings(
    lay: Layout, curves: CurveSet, cw_road: np.ndarray, inter_xy: np.ndarray
) -> list[tuple[int, float, float, int]]:
    """(cw, s_in, s_out, crossed_road) where each carriageway's right sidewalk crosses a road."""
    out = []
    step = 0.05
    for cw in range(len(cw_road)):
        s = np.arange(0.0, curves.length_m[cw], step)
        xy = np.stack(curves.place(np.full(s.shape, cw), s, lay.walk_d_m), axis=1)
        for road in sorted(set(cw_road.tolist()) - {int(cw_road[cw])}):
            inside = road_distance(lay, road, xy) < lay.half_width_m
            for a, b in _runs(inside):
                out.append((cw, float(s[a]) - 0.5 * step, float(s[b - 1]) + 0.5 * step, road))
    return out


def _crossings(town: _Town) -> dict[str, np.ndarray]:
    lay, curves, cw_road, inter_xy, inter_roads = town
    keys = ("cw", "s_in", "s_out", "inter", "phase", "ccw", "cs0", "m", "s_mid")
    rows: dict[str, list] = {k: [] for k in keys}
    for cw, s_in, s_out, road in _sidewalk_crossings(lay, curves, cw_road, inter_xy):
        s_mid = 0.5 * (s_in + s_out)
        mid = np.stack(curves.place(np.array(cw), np.array(s_mid), lay.walk_d_m))
        inter = int(np.argmin(np.linalg.norm(inter_xy - mid, axis=1)))
        crossed = np.flatnonzero(cw_road == road)
        _, cs0, _ = _approach_row(curves, int(crossed[0]), inter_xy[inter], crossed)
        maps = [_cross_map(curves, cw, s_mid, int(c), s) for c, s in zip(crossed, cs0, strict=True)]
        phase = int(np.flatnonzero(inter_roads[inter] == cw_road[cw])[0])
        _add_row(
            rows,
            cw=cw,
            s_in=s_in,
            s_out=s_out,
            inter=inter,
            phase=phase,
            ccw=crossed,
            cs0=cs0,
            m=maps,
            s_mid=s_mid,
        )
    return _stack_rows(rows)


def _lane_profile(curves: CurveSet, cw: int, d_m: float) -> np.ndarray:
    """Comfortable speed on a 1 m grid along one lane: curve speed, with braking room before it."""
    length = float(curves.length_m[cw])
    s = np.arange(0.0, length + 2 * PROFILE_STEP_M, PROFILE_STEP_M)
    limit = np.full(s.shape, 30.0)
    mask = curves.piece_curve == cw
    rows, s0 = curves.piece_rows[mask], curves.piece_s0_m[mask]
    laps = [0.0, length] if curves.closed[cw] else [0.0]
    for (plen, kappa, *_), start in zip(rows, s0, strict=True):
        if kappa == 0.0:
            continue
        v_curve = np.sqrt(_LAT_ACCEL_MPS2 / abs(kappa / (1.0 + kappa * d_m)))
        for lap in laps:
            a, b = start + lap, start + lap + plen
            ahead = np.clip(a - s, 0.0, None)
            v = np.sqrt(v_curve**2 + 2 * _ANTICIPATION_DECEL_MPS2 * ahead)
            limit = np.minimum(limit, np.where(s <= b, v, 30.0))
    return limit


def _profiles(lay: Layout, curves: CurveSet) -> tuple[np.ndarray, np.ndarray]:
    parts, offsets, total = [], [], 0
    for cw in range(len(curves.length_m)):
        for lane in range(lay.n_lanes + 1):
            prof = _lane_profile(curves, cw, float(lay.lane_d(lane)))
            parts.append(prof)
            offsets.append(total)
            total += len(prof)
    return np.concatenate(parts), np.asarray(offsets, dtype=np.int64)


def _chain_order(table: SortedTable, order: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Successor (in original indices) and distance to it of every input of ``table``."""
    nxt_row, ds = table.successors()
    n = len(order)
    nxt = np.full(n, -1, np.int64)
    dist = np.full(n, np.inf)
    nxt[order] = np.where(nxt_row >= 0, order[np.maximum(nxt_row, 0)], -1)
    dist[order] = ds
    return nxt, dist


def _reverse_order(nxt: np.ndarray, dist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    prev = np.full(len(nxt), -1, np.int64)
    prev_dist = np.full(len(nxt), np.inf)
    has = nxt >= 0
    prev[nxt[has]] = np.flatnonzero(has)
    prev_dist[nxt[has]] = dist[has]
    return prev, prev_dist


def build_world(cfg: SynthConfig) -> World:
    """The road network a config describes (cached: every log of a config shares it)."""
    return _build_world(layout_of(cfg))


def _pad(a: np.ndarray, value: float) -> np.ndarray:
    """``a`` with one extra trailing entry, so that clipped or -1 look-ups stay in bounds."""
    return np.append(a, value).astype(a.dtype if a.size else type(value))


def _approach_fields(town: _Town) -> dict:
    lay, curves = town.lay, town.curves
    ap = _approaches(town)
    stop_back = lay.half_width_m + lay.walk_w + 1.0
    s_stop = (ap["s_x"] - stop_back).astype(np.float64)
    stops, stop_order = SortedTable.build(ap["cw"], curves.wrap(ap["cw"], s_stop), curves.wrap_m)
    ap_follow, ap_follow_m = _chain_order(stops, stop_order)
    return dict(
        ap_cw=ap["cw"].astype(np.int64),
        ap_inter=ap["inter"].astype(np.int64),
        ap_phase=ap["phase"].astype(np.int64),
        ap_s_x=ap["s_x"].astype(np.float64),
        ap_s_stop=s_stop,
        ap_s_exit=(ap["s_x"] + lay.half_width_m).astype(np.float64),
        ap_cross_cw=ap["ccw"].astype(np.int64),
        ap_cross_s0=ap["cs0"].astype(np.float64),
        ap_cross_m=ap["m"].astype(np.float64),
        stops=stops,
        stop_ap=_pad(stop_order.astype(np.int64), -1),
        ap_follow=ap_follow,
        ap_follow_m=ap_follow_m,
        ap_box_len_m=np.full(len(s_stop) + 1, lay.half_width_m + stop_back),
    )


def _crossing_fields(town: _Town) -> dict:
    curves = town.curves
    cr = _crossings(town)
    crossings, cr_order = SortedTable.build(cr["cw"], cr["s_in"], curves.wrap_m)
    cr_next, cr_next_m = _chain_order(crossings, cr_order)
    cr_prev, cr_prev_m = _reverse_order(cr_next, cr_next_m)
    return dict(
        cr_cw=cr["cw"].astype(np.int64),
        cr_s_in=_pad(cr["s_in"].astype(np.float64), 0.0),
        cr_s_out=_pad(cr["s_out"].astype(np.float64), 0.0),
        cr_inter=_pad(cr["inter"].astype(np.int64), 0),
        cr_phase=_pad(cr["phase"].astype(np.int64), 0),
        cr_cross_cw=cr["ccw"].astype(np.int64),
        cr_cross_s0=cr["cs0"].astype(np.float64),
        cr_cross_m=cr["m"].astype(np.float64),
        cr_s_mid=_pad(cr["s_mid"].astype(np.float64), 0.0),
        crossings=crossings,
        crossing_row=_pad(cr_order.astype(np.int64), -1),
        cr_next=_pad(cr_next, -1),
        cr_next_m=_pad(cr_next_m, np.inf),
        cr_prev=_pad(cr_prev, -1),
        cr_prev_m=_pad(cr_prev_m, np.inf),
    )


@functools.lru_cache(maxsize=8)
def _build_world(lay: Layout) -> World:
    curves, cw_road, opposite = _carriageways(lay)
    inter_xy, inter_roads = _intersections(lay)
    profile, profile_offset = _profiles(lay, curves)
    town = _Town(lay, curves, cw_road, inter_xy, inter_roads)
    return World(
        layout=lay,
        curves=curves,
        cw_road=cw_road,
        cw_opposite=opposite,
        inter_xy=inter_xy,
        inter_roads=inter_roads,
        profile=profile,
        profile_offset=profile_offset,
        lane_d_table=lay.lane_d(np.arange(lay.n_lanes + 1)).astype(np.float64),
        walk_group_wrap_m=np.repeat(curves.wrap_m, lay.n_walk_lanes),
        kind_group_wrap_m=np.tile(np.append(np.repeat(curves.wrap_m, lay.n_lanes + 1), np.inf), 3),
        **_approach_fields(town),
        **_crossing_fields(town),
    )
