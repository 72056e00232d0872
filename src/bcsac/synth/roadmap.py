"""The world as map polylines (:class:`RawMap`) and signal observations (:class:`RawLights`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bcsac.schema import MapFeatureType, RawLights, RawMap
from bcsac.synth.lights import SignalPlan
from bcsac.synth.world import World, road_distance

__all__ = ["MapBuild", "build_map", "build_lights"]

LANE_ID_BASE = 10_000
EDGE_ID_BASE = 20_000
CROSSWALK_ID_BASE = 30_000
STOP_LINE_ID_BASE = 40_000
LIGHT_ID_BASE = 50_000


@dataclass(frozen=True)
class MapBuild:
    """The map and the lane each signal head controls. ``A`` approaches, ``n`` lanes."""

    raw: RawMap
    incoming_lane_id: np.ndarray
    """(A, n) int64: feature id of the lane ending at each approach's stop line, per lane."""


def _lane_pieces(world: World, cw: int) -> list[tuple[float, float, int]]:
    """``(s0, s1, approach)`` of consecutive lane pieces; ``approach`` >= 0 marks the piece that
    ends at that approach's stop line, ``-2 - approach`` the connector across it, -1 plain."""
    length = float(world.curves.length_m[cw])
    aps = np.flatnonzero(world.ap_cw == cw)
    aps = aps[np.argsort(world.curves.wrap(world.ap_cw[aps], world.ap_s_stop[aps]))]
    if len(aps) == 0:
        return [(0.0, length, -1)]
    stop = world.curves.wrap(world.ap_cw[aps], world.ap_s_stop[aps])
    conn_end = stop + 2 * (world.ap_s_x[aps] - world.ap_s_stop[aps])
    pieces: list[tuple[float, float, int]] = []
    closed = bool(world.curves.closed[cw])
    cursor = float(conn_end[-1] - length) if closed else 0.0
    for a, s0, s1 in zip(aps.tolist(), stop.tolist(), conn_end.tolist(), strict=True):
        pieces.append((cursor, s0, a))
        pieces.append((s0, s1, -2 - a))
        cursor = s1
    if not closed:
        pieces.append((cursor, length, -1))
    return pieces


def _lanes(world: World, step_m: float, feats: list, n_aps: int) -> np.ndarray:
    """Append lane centre lines to ``feats``; returns the (A, n) incoming lane ids."""
    lay = world.layout
    incoming = np.full((n_aps, lay.n_lanes), -1, dtype=np.int64)
    fid = LANE_ID_BASE
    for cw in range(world.n_cw):
        pieces = _lane_pieces(world, cw)
        closed = bool(world.curves.closed[cw])
        for lane in range(lay.n_lanes):
            ids = list(range(fid, fid + len(pieces)))
            fid += len(pieces)
            d = float(lay.lane_d(lane))
            for j, (s0, s1, ap) in enumerate(pieces):
                s = np.linspace(s0, s1, max(2, int(np.ceil((s1 - s0) / step_m)) + 1))
                xy = np.stack(world.curves.place(np.full(s.shape, cw), s, d), axis=1)
                nxt = ids[(j + 1) % len(ids)] if (closed or j + 1 < len(ids)) else None
                succ = [] if nxt is None else [nxt]
                feats.append((ids[j], MapFeatureType.LANE_CENTERLINE, xy, succ))
                if ap >= 0:
                    incoming[ap, lane] = ids[j]
    return incoming


def _edge_runs(world: World, cw: int, step_m: float) -> list[np.ndarray]:
    """Right road edge of a carriageway, minus the parts inside other roads, as polylines."""
    curves, hw = world.curves, world.layout.half_width_m
    length = float(curves.length_m[cw])
    s = np.linspace(0.0, length, max(2, int(np.ceil(length / step_m)) + 1))
    xy = np.stack(curves.place(np.full(s.shape, cw), s, hw), axis=1)
    others = sorted(set(world.cw_road.tolist()) - {int(world.cw_road[cw])})
    dist = [road_distance(world.layout, r, xy) - hw for r in others]
    f = np.min(dist + [np.full(len(s), np.inf)], axis=0)
    out = f > 0
    runs = []
    for a, b in _runs(out):
        pts = xy[a:b]
        if a > 0 and np.isfinite(f[a - 1]) and np.isfinite(f[a]):
            w = f[a - 1] / (f[a - 1] - f[a])
            pts = np.vstack([xy[a - 1] + w * (xy[a] - xy[a - 1]), pts])
        if b < len(s) and np.isfinite(f[b - 1]) and np.isfinite(f[b]):
            w = f[b - 1] / (f[b - 1] - f[b])
            pts = np.vstack([pts, xy[b - 1] + w * (xy[b] - xy[b - 1])])
        runs.append((a, b, pts))
    closed = bool(curves.closed[cw])
    if closed and len(runs) > 1 and runs[0][0] == 0 and runs[-1][1] == len(s):
        runs = [(0, 0, np.vstack([runs[-1][2], runs[0][2][1:]]))] + runs[1:-1]
    return [r[2] for r in runs]


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(edges == 1).tolist(), np.flatnonzero(edges == -1).tolist()
    return list(zip(starts, ends, strict=True))


def _edges(world: World, step_m: float, feats: list) -> None:
    fid = EDGE_ID_BASE
    for cw in range(world.n_cw):
        for pts in _edge_runs(world, cw, step_m):
            feats.append((fid, MapFeatureType.ROAD_EDGE, pts, []))
            fid += 1


def _crosswalks_and_stops(world: World, feats: list) -> None:
    lay, curves = world.layout, world.curves
    for x in range(len(world.cr_cw)):
        s = np.array(
            [
                world.cr_s_in[x],
                world.cr_s_out[x],
                world.cr_s_out[x],
                world.cr_s_in[x],
                world.cr_s_in[x],
            ]
        )
        d = lay.half_width_m + np.array([0.0, 0.0, lay.walk_w, lay.walk_w, 0.0])
        xy = np.stack(curves.place(np.full(5, world.cr_cw[x]), s, d), axis=1)
        feats.append((CROSSWALK_ID_BASE + x, MapFeatureType.CROSSWALK, xy, []))
    for a in range(len(world.ap_cw)):
        d = np.array([0.0, lay.n_lanes * lay.lane_w + lay.bike_w])
        s = np.full(2, world.ap_s_stop[a])
        xy = np.stack(curves.place(np.full(2, world.ap_cw[a]), s, d), 1)
        feats.append((STOP_LINE_ID_BASE + a, MapFeatureType.STOP_LINE, xy, []))


def build_map(world: World, step_m: float) -> MapBuild:
    """All map features: lanes (split at stop lines and intersections), road edges, crosswalks,
    stop lines; polylines sampled about ``step_m`` apart."""
    feats: list[tuple[int, MapFeatureType, np.ndarray, list[int]]] = []
    incoming = _lanes(world, step_m, feats, len(world.ap_cw))
    _edges(world, step_m, feats)
    _crosswalks_and_stops(world, feats)
    sizes = [len(f[2]) for f in feats]
    n_succ = [len(f[3]) for f in feats]
    raw = RawMap(
        feature_id=np.array([f[0] for f in feats], dtype=np.int64),
        feature_type=np.array([int(f[1]) for f in feats], dtype=np.int8),
        offsets=np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64),
        points_xy=np.concatenate([f[2] for f in feats]).astype(np.float64),
        successor_offsets=np.concatenate([[0], np.cumsum(n_succ)]).astype(np.int64),
        successor_ids=np.array([i for f in feats for i in f[3]], dtype=np.int64),
    )
    return MapBuild(raw=raw, incoming_lane_id=incoming)


def build_lights(
    world: World, plan: SignalPlan, incoming_lane_id: np.ndarray, t_s: np.ndarray, t_ns: np.ndarray
) -> RawLights:
    """One head per (approach, driving lane) at its stop point, observed at every time in ``t_s``
    ((K,) log seconds, with their (K,) int64 timestamps ``t_ns``)."""
    lay = world.layout
    n_ap = len(world.ap_cw)
    ap = np.repeat(np.arange(n_ap), lay.n_lanes)
    lane = np.tile(np.arange(lay.n_lanes), n_ap)
    x, y = world.curves.place(world.ap_cw[ap], world.ap_s_stop[ap], lay.lane_d(lane))
    states = plan.state(t_s)[:, world.ap_inter[ap], world.ap_phase[ap]]  # (K, L)
    n_heads = len(ap)
    return RawLights(
        light_id=LIGHT_ID_BASE + np.arange(n_heads, dtype=np.int64),
        light_xy=np.stack([x, y], axis=1).reshape(-1, 2),
        lane_id=incoming_lane_id[ap, lane].astype(np.int64),
        light_index=np.tile(np.arange(n_heads, dtype=np.int32), len(t_s)),
        time_ns=np.repeat(np.asarray(t_ns, dtype=np.int64), n_heads),
        state=states.reshape(-1).astype(np.int8),
    )
