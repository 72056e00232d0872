"""Pedestrians: walking or standing on sidewalks, crossing at crosswalks on their walk signal,
and (hazards) running across a road between parked cars."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bcsac.schema import AgentType, LightState
from bcsac.synth.agents import Movers, Peds, Registry, free_slots
from bcsac.synth.traffic import MoverView, Obstacles
from bcsac.synth.world import World

__all__ = [
    "PedView",
    "ped_view",
    "ped_step",
    "ped_obstacles",
    "spawn_peds",
    "add_runner_ped",
    "PED_SIZE_M",
]

PED_SIZE_M = 0.6
"""Pedestrian boxes are square."""
_STOP_DECEL_MPS2 = 0.7
_WALK_ACCEL_MPS2 = 1.0
_RUN_ACCEL_MPS2 = 4.0


@dataclass(frozen=True)
class PedView:
    """Per-step velocities and heading offsets of the pedestrian slots, (P,) each."""

    s_dot: np.ndarray
    d_dot: np.ndarray
    heading_rel: np.ndarray
    """Heading relative to the carriageway tangent."""
    crossing: np.ndarray
    """Crosswalk each pedestrian is on (-1 if none)."""
    rel_s: np.ndarray
    """Arc length relative to that crosswalk's middle."""
    ahead: np.ndarray
    """Next crosswalk in the walking direction (-1 if on one or none)."""
    kerb_m: np.ndarray
    """Distance to its kerb."""
    stretch: np.ndarray
    """Path length per unit of reference arc length (walking speeds are path speeds)."""
    s_mod: np.ndarray
    """Wrapped arc length."""
    piece: np.ndarray
    """Reference-curve piece."""


def _on_crossing(
    world: World,
    cw: np.ndarray,
    s_m: np.ndarray,
    margin_m: float = 0.0,
) -> np.ndarray:
    """(n,) bool: sidewalk positions on a crosswalk, or within ``margin`` of one."""
    s_mod = world.curves.wrap(cw, s_m)
    nxt, nxt_s, prv, prv_s = world.crossings.around(cw, s_mod)
    x = world.crossing_row[np.maximum(prv, 0)]
    after = (prv >= 0) & (s_mod < prv_s + world.cr_s_out[x] - world.cr_s_in[x] + margin_m)
    return after | ((nxt >= 0) & (nxt_s - s_mod < margin_m))


def _crowded(peds: Peds, cw: np.ndarray, lane: np.ndarray, s_m: np.ndarray) -> np.ndarray:
    """(n,) bool: another pedestrian is within a metre in the same pedestrian lane."""
    on = np.flatnonzero(peds.active & ~peds.crossing_road)
    same = (peds.cw[on][None, :] == cw[:, None]) & (peds.lane[on][None, :] == lane[:, None])
    return (same & (np.abs(_ds(peds.s_m[on][None, :] - s_m[:, None], peds.wrap_m[on])) < 1.0)).any(
        axis=1
    )


def _ds(ds_m: np.ndarray, wrap_m: np.ndarray) -> np.ndarray:
    """Arc-length differences wrapped into [-lap/2, lap/2) where the carriageway is closed."""
    closed = np.isfinite(wrap_m)
    lap = np.where(closed, wrap_m, 1.0)
    return np.where(closed, np.mod(ds_m + 0.5 * lap, lap) - 0.5 * lap, ds_m)


def _runner_blocked(world: World, peds: Peds, mv: Movers, view: MoverView) -> np.ndarray:
    """(P,) bool: a running pedestrian whose next half metre is taken by a vehicle's side (a car
    it already touches does not stop it)."""
    blocked = np.zeros(peds.capacity, bool)
    run = np.flatnonzero(peds.active & peds.crossing_road & (peds.v_des_mps > 0))
    on = np.flatnonzero(mv.active)
    if len(run) == 0:
        return blocked
    half = 0.5 * PED_SIZE_M
    for k in run.tolist():
        cw, d = int(peds.cw[k]), float(peds.d_m[k])
        s = float(np.mod(peds.s_m[k], peds.wrap_m[k]))
        length = float(world.curves.length_m[cw])
        opp = int(world.cw_opposite[cw])
        for c, s_c, d_c, ahead in ((cw, s, d, -0.5), (opp, length - s, -d, 0.5)):
            m = on[mv.cw[on] == c]
            along = np.abs(_ds(view.s_mod[m] - s_c, mv.wrap_m[m])) < mv.half_len_m[m] + half
            lo, hi = view.d_m[m] - 0.5 * mv.width_m[m], view.d_m[m] + 0.5 * mv.width_m[m]
            now = (hi > d_c - half) & (lo < d_c + half)
            nxt = (hi > d_c + ahead - half) & (lo < d_c + ahead + half)
            blocked[k] |= bool(np.any(along & nxt & ~now))
    return blocked


def init_crossings(world: World, peds: Peds, slots: np.ndarray) -> None:
    """The crosswalk each new walker is on or walks towards next."""
    s = peds.s_m[slots]
    s_mod = np.mod(s, peds.wrap_m[slots])
    nxt, nxt_s, prv, prv_s = world.crossings.around(peds.cw[slots], s_mod)
    x_n = np.where(nxt >= 0, world.crossing_row[np.maximum(nxt, 0)], -1)
    x_p = np.where(prv >= 0, world.crossing_row[np.maximum(prv, 0)], -1)
    width = world.cr_s_out[np.maximum(x_p, 0)] - world.cr_s_in[np.maximum(x_p, 0)]
    use_prev = ((x_p >= 0) & (s_mod < prv_s + width)) | (peds.direction[slots] < 0)
    x = np.where(use_prev, x_p, x_n)
    peds.cross[slots] = np.where(peds.direction[slots] == 0, -1, x)
    peds.cross_in_m[slots] = np.where(use_prev, prv_s, nxt_s) + (s - s_mod)


def _crossing_state(world: World, peds: Peds) -> tuple[np.ndarray, ...]:
    """(crosswalk the walker is on or -1, crosswalk ahead or -1, distance to its kerb,
    arc length relative to the current crosswalk's middle)."""
    x = peds.cross
    xs = np.maximum(x, 0)
    s_in = peds.cross_in_m
    s_out = s_in + world.cr_s_out[xs] - world.cr_s_in[xs]
    s = peds.s_m
    fwd = peds.direction >= 0
    on = (x >= 0) & np.where(fwd, (s >= s_in) & (s < s_out), (s <= s_out) & (s > s_in))
    kerb = np.where(fwd, s_in - s, s - s_out)
    rel = s - (s_in + world.cr_s_mid[xs] - world.cr_s_in[xs])
    return np.where(on, x, -1), np.where(on, -1, x), kerb, rel


def advance_crossings(world: World, peds: Peds) -> None:
    """Walkers past the far kerb of their crosswalk head for the next one."""
    x = peds.cross
    xs = np.maximum(x, 0)
    width = world.cr_s_out[xs] - world.cr_s_in[xs]
    fwd_done = (x >= 0) & (peds.direction > 0) & (peds.s_m >= peds.cross_in_m + width)
    bwd_done = (x >= 0) & (peds.direction < 0) & (peds.s_m <= peds.cross_in_m)
    if fwd_done.any():
        k = np.flatnonzero(fwd_done)
        peds.cross_in_m[k] += world.cr_next_m[x[k]]
        peds.cross[k] = world.cr_next[x[k]]
    if bwd_done.any():
        k = np.flatnonzero(bwd_done)
        peds.cross_in_m[k] -= world.cr_prev_m[x[k]]
        peds.cross[k] = world.cr_prev[x[k]]


def _walk_allowed(
    world: World, x: np.ndarray, light: np.ndarray, green_left: np.ndarray, v_des: np.ndarray
) -> np.ndarray:
    """Walk signal at crosswalk ``x`` with enough green left to get across at ``v_des``."""
    if len(world.cr_cw) == 0:
        return np.ones(x.shape, bool)
    xs = np.maximum(x, 0)
    inter, phase = world.cr_inter[xs], world.cr_phase[xs]
    need = (world.cr_s_out[xs] - world.cr_s_in[xs]) / np.maximum(v_des, 0.5) + 1.0
    ok = (light[inter, phase] == LightState.GREEN) & (green_left[inter, phase] >= need)
    return ok | (x < 0)


def ped_view(world: World, peds: Peds) -> PedView:
    """Velocities, headings and crosswalk state of every pedestrian at the current time."""
    on_x, x_ahead, kerb, rel = _crossing_state(world, peds)
    runner = peds.active & peds.crossing_road
    walker = peds.active & ~peds.crossing_road
    heading_rel = np.where(runner, 0.5 * np.pi, np.where(peds.direction < 0, np.pi, 0.0))
    s_mod = np.mod(peds.s_m, peds.wrap_m)
    piece = world.curves.piece_of(peds.cw, s_mod)
    stretch = 1.0 + world.curves.piece_rows[piece, 1] * peds.d_m
    return PedView(
        s_dot=np.where(walker, peds.direction * peds.v_mps / stretch, 0.0),
        d_dot=np.where(runner, -peds.v_mps, 0.0),
        heading_rel=heading_rel,
        crossing=on_x,
        rel_s=rel,
        ahead=x_ahead,
        kerb_m=kerb,
        stretch=stretch,
        s_mod=s_mod,
        piece=piece,
    )


def ped_step(
    world: World,
    peds: Peds,
    view: PedView,
    light: np.ndarray,
    green_left: np.ndarray,
    t_s: float,
    dt_s: float,
    mv: Movers,
    mv_view: MoverView,
) -> None:
    """Advance every pedestrian one step: walk, wait at kerbs for the walk signal, run across
    (but not into the side of a car)."""
    walker = peds.active & ~peds.crossing_road
    runner = peds.active & peds.crossing_road
    dist = view.kerb_m - peds.wait_back_m
    hold = walker & ~_walk_allowed(world, view.ahead, light, green_left, peds.v_des_mps)
    v_stop = np.minimum(peds.v_des_mps, np.sqrt(2 * _STOP_DECEL_MPS2 * np.maximum(dist, 0.0)))
    v_tgt = np.where(hold, v_stop, peds.v_des_mps)
    gap = _follow_gap(world, peds, walker)
    v_tgt = np.where(walker, np.minimum(v_tgt, np.maximum((gap - 0.3) / 0.8, 0.0)), v_tgt)
    stuck = _runner_blocked(world, peds, mv, mv_view)
    v_tgt = np.where(runner & ((t_s < peds.start_s) | stuck), 0.0, v_tgt)
    v_prev = peds.v_mps.copy()
    up = np.where(runner, _RUN_ACCEL_MPS2, _WALK_ACCEL_MPS2) * dt_s
    v_new = np.where(v_tgt < v_prev, v_tgt, np.minimum(v_tgt, v_prev + up))
    step = 0.5 * (v_prev + v_new) * dt_s
    room = np.where(hold, np.maximum(dist, 0.0), np.inf)
    room = np.where(walker, np.minimum(room, np.maximum(gap - 0.1, 0.0)), room)
    room = np.where(stuck, 0.0, room)
    clamped = step > room
    step = np.where(clamped, room, step)
    peds.v_mps[:] = np.where(clamped, np.maximum(2.0 * room / dt_s - v_prev, 0.0), v_new)
    moved = world.curves.advance(view.piece, peds.s_m, view.s_mod, peds.d_m, peds.direction * step)
    peds.s_m[:] = np.where(walker, moved, peds.s_m)
    peds.d_m[:] -= np.where(runner, step, 0.0)
    peds.life[:] -= np.where(peds.direction == 0, dt_s, step)
    advance_crossings(world, peds)
    _despawn(world, peds, view.crossing)


def _follow_gap(world: World, peds: Peds, walker: np.ndarray) -> np.ndarray:
    """Gap of each walker to the one ahead in its pedestrian lane (``inf`` if none)."""
    gap = np.full(peds.capacity, np.inf)
    k = np.flatnonzero(walker & (peds.direction != 0))
    if len(k) < 2:
        return gap
    group = peds.cw[k] * world.layout.n_walk_lanes + peds.lane[k]
    s = np.mod(peds.s_m[k], peds.wrap_m[k])
    order = np.lexsort((s, group))
    g, s, k = group[order], s[order], k[order]
    lap = world.walk_group_wrap_m[g]
    first = np.r_[True, g[1:] != g[:-1]]
    start = np.maximum.accumulate(np.where(first, np.arange(len(g)), 0))
    last = np.r_[g[1:] != g[:-1], True]
    end = np.minimum.accumulate(np.where(last, np.arange(len(g)), len(g))[::-1])[::-1]
    nxt = np.where(last, start, np.arange(len(g)) + 1)
    prv = np.where(first, end, np.arange(len(g)) - 1)
    ring = np.isfinite(lap)
    ahead = np.where(last, np.where(ring, s[nxt] + lap, np.inf), s[nxt]) - s
    behind = s - np.where(first, np.where(ring, s[prv] - lap, -np.inf), s[prv])
    single = start == end
    gap_k = np.where(peds.direction[k] > 0, ahead, behind) - PED_SIZE_M
    gap[k] = np.where(single, np.inf, gap_k)
    return gap


def _despawn(world: World, peds: Peds, on_x: np.ndarray) -> None:
    length = world.curves.length_m[peds.cw]
    open_cw = ~world.curves.closed[peds.cw]
    off_end = open_cw & ((peds.s_m < 0.5) | (peds.s_m > length - 0.5))
    done = (peds.life <= 0) & (on_x < 0) & ~peds.crossing_road
    across = peds.crossing_road & (peds.d_m < -world.layout.walk_d_m)
    gone = peds.active & (off_end | done | across)
    peds.active[gone] = False
    peds.uid[gone] = -1


def ped_obstacles(world: World, peds: Peds, view: PedView) -> Obstacles:
    """Lane obstacles: crosswalk users block their half of the road (and the approach to it);
    pedestrians running across block the lanes they overlap, in both directions."""
    lay = world.layout
    n1 = lay.n_lanes + 1
    on = np.flatnonzero(peds.active & (view.crossing >= 0))
    run = np.flatnonzero(peds.active & peds.crossing_road)
    if len(on) == 0 and len(run) == 0:
        return Obstacles.empty()
    x = view.crossing[on]
    m = world.cr_cross_m[x]  # (n, 2, 2, 2)
    rel, d = view.rel_s[on][:, None], peds.d_m[on][:, None]
    s_c = world.cr_cross_s0[x] + m[:, :, 0, 0] * rel + m[:, :, 0, 1] * d
    d_c = m[:, :, 1, 0] * rel + m[:, :, 1, 1] * d
    near = ((d_c > -3.0) & (d_c < lay.half_width_m + 0.5)).ravel()
    cw_c = world.cr_cross_cw[x].ravel()[near]
    s_c = s_c.ravel()[near] - 0.5 * PED_SIZE_M - 0.5
    group = [(cw_c[:, None] * n1 + np.arange(n1)[None, :]).ravel()]
    s_all = [np.repeat(world.curves.wrap(cw_c, s_c), n1)]
    if len(run):
        g, s = _runner_obstacles(world, peds, run)
        group.append(g)
        s_all.append(s)
    return Obstacles(group=np.concatenate(group).astype(np.int64), s_m=np.concatenate(s_all))


RUNNER_ANTICIPATION_S = 1.0
"""Drivers treat a running pedestrian as blocking the lanes it reaches within this time..."""
_FAR_SIDE_ANTICIPATION_S = 1.5
"""... or this, on the far carriageway (where parked cars do not hide it)."""


def runner_visible_d(world: World) -> float:
    """A running pedestrian is seen once it is past the parked cars (lateral offset below this)."""
    lay = world.layout
    return lay.n_lanes * lay.lane_w + lay.bike_w + 0.3


def _runner_obstacles(world: World, peds: Peds, run: np.ndarray) -> tuple[np.ndarray, ...]:
    """Lane obstacles of pedestrians running across (towards ``d < 0``) on both carriageways."""
    lay = world.layout
    n1 = lay.n_lanes + 1
    lo = world.lane_d_table - np.append(np.full(lay.n_lanes, 0.5 * lay.lane_w), 0.5 * lay.bike_w)
    hi = lo + np.append(np.full(lay.n_lanes, lay.lane_w), lay.bike_w)
    cw, d, v = peds.cw[run], peds.d_m[run], peds.v_mps[run]
    s = world.curves.wrap(cw, peds.s_m[run])
    reach = 0.5 * PED_SIZE_M + 0.4
    seen = (d < runner_visible_d(world))[:, None]
    reach_lo = d - reach - v * RUNNER_ANTICIPATION_S
    near = seen & (d[:, None] + reach > lo) & (reach_lo[:, None] < hi)
    d_far = -d
    far = (d_far[:, None] + reach + v[:, None] * _FAR_SIDE_ANTICIPATION_S > lo) & (
        d_far[:, None] - reach < hi
    )
    i, lane = np.nonzero(near)
    j, lane2 = np.nonzero(far)
    opp = world.cw_opposite[cw]
    group = np.concatenate([cw[i] * n1 + lane, opp[j] * n1 + lane2])
    s_near = s[i] - 0.5 * PED_SIZE_M - 0.5
    s_far = world.curves.length_m[cw[j]] - s[j] - 0.5 * PED_SIZE_M - 0.5
    s_all = np.concatenate([world.curves.wrap(cw[i], s_near), world.curves.wrap(opp[j], s_far)])
    return group, s_all


def spawn_peds(world: World, peds: Peds, reg: Registry, rng: np.random.Generator, n: int) -> None:
    """Up to ``n`` new pedestrians at random sidewalk places (not on crosswalks)."""
    slots = free_slots(peds.active, n)
    n = len(slots)
    if n == 0:
        return
    lengths = world.curves.length_m
    cw = rng.choice(len(lengths), size=n, p=lengths / lengths.sum())
    s = rng.uniform(2.0, lengths[cw] - 2.0)
    standing = rng.random(n) < 0.15
    direction = np.where(standing, 0, np.where(rng.random(n) < 0.5, -1, 1))
    lane = _walk_lanes(world.layout.n_walk_lanes, direction, rng)
    corner = world.layout.walk_w + 1.0
    keep = ~np.where(standing, _on_crossing(world, cw, s, corner), _on_crossing(world, cw, s))
    keep &= ~_crowded(peds, cw, lane, s)
    slots, cw, s, lane = slots[keep], cw[keep], s[keep], lane[keep]
    standing, direction = standing[keep], direction[keep]
    n = len(slots)
    uid = reg.add(AgentType.PEDESTRIAN, np.full(n, PED_SIZE_M), np.full(n, PED_SIZE_M))
    peds.active[slots], peds.uid[slots], peds.cw[slots], peds.s_m[slots] = True, uid, cw, s
    peds.d_m[slots] = world.layout.walk_lane_d(lane)
    peds.direction[slots], peds.lane[slots] = direction, lane
    v_des = np.where(standing, 0.0, np.clip(rng.normal(1.35, 0.15, n), 0.9, 1.8))
    peds.v_des_mps[slots], peds.v_mps[slots] = v_des, v_des
    peds.life[slots] = np.where(standing, rng.uniform(10.0, 60.0, n), rng.uniform(40.0, 260.0, n))
    # wait before the corner where the crossing road's sidewalk meets this one
    peds.wait_back_m[slots] = world.layout.walk_w + rng.uniform(0.2, 0.7, n)
    peds.crossing_road[slots] = False
    peds.start_s[slots] = 0.0
    peds.wrap_m[slots] = world.curves.wrap_m[cw]
    init_crossings(world, peds, slots)


def _walk_lanes(n_lanes: int, direction: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Pedestrian lane per direction: standing ones at the building side, walkers against the
    carriageway's direction at the kerb, walkers with it in between."""
    stand0 = n_lanes - max(1, n_lanes // 3)
    split = max(1, stand0 // 2)
    u = rng.random(len(direction))
    lo = np.where(direction == 0, stand0, np.where(direction < 0, 0, split))
    hi = np.where(direction == 0, n_lanes, np.where(direction < 0, split, stand0))
    return (lo + np.floor(u * (hi - lo))).astype(np.int64)


def add_runner_ped(
    world: World, peds: Peds, reg: Registry, cw: int, s_m: float, speed_mps: float, start_s: float
) -> int:
    """A hazard pedestrian at the kerb of ``cw`` at ``s`` who runs across from ``start_s``.

    Returns its uid, or -1 if the pool is full.
    """
    slots = free_slots(peds.active, 1)
    if len(slots) == 0:
        return -1
    k = int(slots[0])
    uid = int(reg.add(AgentType.PEDESTRIAN, np.array([PED_SIZE_M]), np.array([PED_SIZE_M]))[0])
    peds.active[k], peds.uid[k], peds.cw[k], peds.s_m[k] = True, uid, cw, s_m
    peds.d_m[k] = world.layout.half_width_m + 0.5
    peds.direction[k], peds.v_mps[k], peds.v_des_mps[k] = 0, 0.0, speed_mps
    peds.life[k], peds.wait_back_m[k] = 1.0, 0.0
    peds.crossing_road[k], peds.start_s[k] = True, start_s
    peds.wrap_m[k], peds.cross[k] = world.curves.wrap_m[cw], -1
    return uid
