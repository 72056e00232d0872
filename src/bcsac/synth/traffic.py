"""Vehicles, cyclists and the ego: IDM car following along lanes, signals, lane changes.

Everything is vectorised over the slots of a :class:`Movers` pool; one call advances one internal
time step. Interactions besides car following:

* stop lines: a mover stops at a non-green signal unless it committed to cross on yellow (it could
  not stop comfortably), or is a red-light runner;
* crossing traffic: a mover in an intersection box, or committed to enter it, is a "wall" across
  every lane of the crossing road; movers wait for walls before they enter a box (the ego always);
* pedestrians on crosswalks block their half of the road; pedestrians running across a road block
  the lanes they are in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bcsac.schema import AgentType, LightState
from bcsac.synth.agents import Movers, Registry, free_slots
from bcsac.synth.tables import LaneTable
from bcsac.synth.world import World

__all__ = [
    "EgoModel",
    "MoverView",
    "Obstacles",
    "lateral",
    "MoverTable",
    "Constraints",
    "perceive",
    "current_gaps",
    "mover_table",
    "constraint_gaps",
    "signal_constraint",
    "init_stops",
    "advance_stops",
    "block_all_lanes",
    "walls",
    "accelerate",
    "lane_change_decisions",
    "start_lane_change",
    "spawn_at_entries",
    "despawn",
    "sample_drivers",
    "place_movers",
]

_EGO = 0
"""Slot of the ego."""
_COMMIT_DECEL_MPS2 = 4.0
"""A mover that would need more than this to stop at a yellow signal crosses instead."""
_EGO_COMMIT_DECEL_MPS2 = 3.0
_MAX_LC_ANGLE_RAD = np.radians(18.0)
"""Steepest heading relative to the lane during a lane change (slow lane changes are longer)."""


@dataclass(frozen=True)
class EgoModel:
    """The careful human driver's extras: lateral wobble along ``s``, accel noise and lag."""

    wobble: np.ndarray
    """(3, 3) rows ``[amplitude_m, wavenumber_1pm, phase_rad]`` of the lateral wobble."""
    noise: np.ndarray
    """(1,) current acceleration-noise value (an Ornstein-Uhlenbeck process)."""
    distracted: np.ndarray
    """(2,) ``[start_s, end_s)`` of a lapse of attention: the ego keeps its acceleration (set by
    severe hazards, so that the careful driver usually but not always avoids contact)."""
    lag_s: float = 0.4
    noise_mps2: float = 0.12
    noise_tau_s: float = 2.0

    @staticmethod
    def sample(rng: np.random.Generator) -> EgoModel:
        wobble = np.stack(
            [
                rng.uniform(0.03, 0.08, 3),
                2 * np.pi / rng.uniform(60.0, 250.0, 3),
                rng.uniform(0, 2 * np.pi, 3),
            ],
            axis=1,
        )
        return EgoModel(wobble=wobble, noise=np.zeros(1), distracted=np.full(2, -np.inf))

    def distract(self, start_s: float, duration_s: float) -> None:
        self.distracted[:] = (start_s, start_s + duration_s)

    def offset(self, s_m: float) -> tuple[float, float]:
        """Lateral wobble and its slope d(offset)/ds at arc length ``s``."""
        w = slope = 0.0
        for amp, k, ph in self.wobble.tolist():
            w += amp * math.sin(k * s_m + ph)
            slope += amp * k * math.cos(k * s_m + ph)
        return w, slope


@dataclass(frozen=True)
class MoverView:
    """Derived per-step quantities of the movers, (M,) each."""

    s_mod: np.ndarray
    """Arc length wrapped into the carriageway."""
    d_m: np.ndarray
    """Lateral offset (lane-change profile + bias + ego wobble)."""
    slope: np.ndarray
    """d(d)/ds, for headings and lateral velocity."""
    group: np.ndarray
    """Lane group ``cw * (n_lanes + 1) + lane`` (a dummy group for free slots)."""
    stretch: np.ndarray
    """Path length per unit of reference arc length, ``1 + curvature * d``: speeds are path
    speeds, so ``ds/dt = v / stretch``."""
    piece: np.ndarray
    """Reference-curve piece each mover is on."""


@dataclass(frozen=True)
class Obstacles:
    """Static-in-``s`` obstacles for one step: (Q,) lane group and arc length of each."""

    group: np.ndarray
    s_m: np.ndarray

    @staticmethod
    def empty() -> Obstacles:
        return Obstacles(np.zeros(0, np.int64), np.zeros(0))


def _smoothstep(phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Quintic (minimum-jerk) step and its derivative on [0, 1]."""
    return phi**3 * (10 - 15 * phi + 6 * phi**2), 30 * phi**2 * (1 - phi) ** 2


def lateral(world: World, mv: Movers, ego: EgoModel) -> MoverView:
    """Lateral offsets, finishing lane changes that are complete."""
    lay = world.layout
    s_mod = np.mod(mv.s_m, mv.wrap_m)
    d = world.lane_d_table[mv.lane] + mv.bias_m
    slope = np.zeros(mv.capacity)
    lc = np.flatnonzero(mv.lc_on)
    if len(lc):
        phi = np.minimum(np.maximum((mv.s_m[lc] - mv.lc_s0_m[lc]) / mv.lc_len_m[lc], 0.0), 1.0)
        step, dstep = _smoothstep(phi)
        jump = mv.lc_d1_m[lc] - mv.lc_d0_m[lc]
        d[lc] = mv.lc_d0_m[lc] + jump * step + mv.bias_m[lc]
        slope[lc] = jump * dstep / mv.lc_len_m[lc]
        mv.lc_on[lc[phi >= 1.0]] = False
    w, w_slope = ego.offset(float(mv.s_m[_EGO]))
    d[_EGO] += w
    slope[_EGO] += w_slope
    n1 = lay.n_lanes + 1
    group = np.where(mv.active, mv.cw * n1 + mv.lane, world.n_cw * n1)
    piece = world.curves.piece_of(mv.cw, s_mod)
    stretch = 1.0 + world.curves.piece_rows[piece, 1] * d
    return MoverView(s_mod=s_mod, d_m=d, slope=slope, group=group, stretch=stretch, piece=piece)


KINDS = 3
"""Entry kinds of the combined lane table: movers, walls, pedestrians."""


@dataclass(frozen=True)
class MoverTable:
    """The combined lane table and the movers' own entries (Q = M + lane changers), which are also
    the queries for what is ahead of each mover."""

    table: LaneTable
    sec: np.ndarray
    """Slots of the lane changers (their second entry, in the lane they leave)."""
    group: np.ndarray
    """(Q,) mover lane groups."""
    s_m: np.ndarray
    """(Q,) wrapped centre arc lengths."""
    front_m: np.ndarray
    """(Q,) wrapped arc lengths of the fronts."""


def mover_table(
    world: World, mv: Movers, view: MoverView, walls_: Obstacles, peds: Obstacles
) -> MoverTable:
    """One lane table of movers (lane changers occupy both lanes), walls and pedestrian obstacles;
    kind ``k`` lives in groups shifted by ``k * (G + 1)``."""
    n1 = world.layout.n_lanes + 1
    g1 = world.n_cw * n1 + 1
    sec = np.flatnonzero(mv.active & mv.lc_on)
    if len(sec):
        idx = np.concatenate([np.arange(mv.capacity), sec])
        group = np.concatenate([view.group, mv.cw[sec] * n1 + mv.lane_from[sec]])
        s, half, v = view.s_mod[idx], mv.half_len_m[idx], mv.v_mps[idx]
    else:
        idx, group, s = np.arange(mv.capacity), view.group, view.s_mod
        half, v = mv.half_len_m, mv.v_mps
    n_obs = len(walls_.group) + len(peds.group)
    table = LaneTable.build(
        np.concatenate([group, walls_.group + g1, peds.group + 2 * g1]),
        np.concatenate([s, walls_.s_m, peds.s_m]),
        np.concatenate([half, np.zeros(n_obs)]),
        np.concatenate([v, np.zeros(n_obs)]),
        np.concatenate([idx, np.full(n_obs, -1)]),
        world.kind_group_wrap_m,
    )
    return MoverTable(table=table, sec=sec, group=group, s_m=s, front_m=s + half)


def constraint_gaps(
    world: World,
    mt: MoverTable,
    capacity: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gap to, speed of and slot of the nearest mover / wall / pedestrian ahead in any lane a
    mover occupies: (3, M) each (``inf`` gap, slot -1 where none)."""
    g1 = world.n_cw * (world.layout.n_lanes + 1) + 1
    q = len(mt.group)
    row, rear = mt.table.ahead(
        np.concatenate([mt.group, mt.group + g1, mt.group + 2 * g1]),
        np.concatenate([mt.s_m, mt.s_m, mt.s_m]),
    )
    gap = rear.reshape(KINDS, q) - mt.front_m
    row = row.reshape(KINDS, q)
    if len(mt.sec) == 0:
        return gap, mt.table.v_mps[row], mt.table.owner[row]
    m, sec = capacity, mt.sec
    best_gap, best_row = gap[:, :m].copy(), row[:, :m].copy()
    better = gap[:, m:] < best_gap[:, sec]
    k, i = np.nonzero(better)
    best_gap[k, sec[i]] = gap[k, m + i]
    best_row[k, sec[i]] = row[k, m + i]
    return best_gap, mt.table.v_mps[best_row], mt.table.owner[best_row]


@dataclass(frozen=True)
class SignalInfo:
    """Per-mover (M,) view of the next stop line and the intersection being crossed."""

    gap_m: np.ndarray
    """Gap to the next stop line if the mover must stop there, else ``inf``."""
    dist_next_m: np.ndarray
    """Distance from the front to the next stop line (``inf`` if none)."""
    in_box: np.ndarray
    """Past the last stop line and not yet clear of that intersection's crossing road."""

    @staticmethod
    def none(capacity: int) -> SignalInfo:
        inf = np.full(capacity, np.inf)
        return SignalInfo(gap_m=inf, dist_next_m=inf.copy(), in_box=np.zeros(capacity, bool))


def init_stops(world: World, mv: Movers, slots: np.ndarray) -> None:
    """Next stop line and current intersection of newly placed movers."""
    front = mv.s_m[slots] + mv.half_len_m[slots]
    front_mod = np.mod(front, mv.wrap_m[slots])
    nxt, nxt_s, prv, prv_s = world.stops.around(mv.cw[slots], front_mod)
    mv.next_ap[slots] = np.where(nxt >= 0, world.stop_ap[np.maximum(nxt, 0)], -1)
    mv.next_stop_m[slots] = np.where(nxt >= 0, front + (nxt_s - front_mod), np.inf)
    mv.box_ap[slots] = np.where(prv >= 0, world.stop_ap[np.maximum(prv, 0)], -1)
    mv.box_stop_m[slots] = np.where(prv >= 0, front + (prv_s - front_mod), -np.inf)


def advance_stops(world: World, mv: Movers) -> None:
    """Movers whose front passed their next stop line enter that intersection."""
    passed = mv.active & (mv.next_ap >= 0) & (mv.s_m + mv.half_len_m >= mv.next_stop_m)
    if not passed.any():
        return
    k = np.flatnonzero(passed)
    ap = mv.next_ap[k]
    mv.box_ap[k], mv.box_stop_m[k] = ap, mv.next_stop_m[k]
    mv.next_ap[k] = world.ap_follow[ap]
    mv.next_stop_m[k] = mv.next_stop_m[k] + world.ap_follow_m[ap]


def signal_constraint(world: World, mv: Movers, light_ap: np.ndarray) -> SignalInfo:
    """Stop-line gaps given the (A,) signal state of every approach; updates yellow commitments."""
    front = mv.s_m + mv.half_len_m
    ap_n = mv.next_ap
    dist = mv.next_stop_m - front
    state = light_ap[ap_n]
    pending = (ap_n >= 0) & (state != LightState.GREEN) & (mv.commit != ap_n) & ~mv.runner
    commit_now = (
        pending & (state == LightState.YELLOW) & (dist < mv.v_mps**2 / (2 * mv.b_commit_mps2))
    )
    if commit_now.any():
        mv.commit[commit_now] = ap_n[commit_now]
    must_stop = pending & ~commit_now
    box_len = world.ap_box_len_m[mv.box_ap]
    in_box = mv.active & (mv.box_ap >= 0) & (front - mv.box_stop_m < box_len + 2 * mv.half_len_m)
    return SignalInfo(gap_m=np.where(must_stop, dist, np.inf), dist_next_m=dist, in_box=in_box)


def walls(world: World, mv: Movers, view: MoverView, sig: SignalInfo) -> Obstacles:
    """Walls across the crossing road for movers inside, or committed to, an intersection."""
    approaching = (
        (mv.commit == mv.next_ap)
        & (mv.next_ap >= 0)
        & (sig.dist_next_m < np.maximum(30.0, 3.0 * mv.v_mps))
    )
    src = np.flatnonzero(mv.active & (sig.in_box | approaching))
    if len(src) == 0:
        return Obstacles.empty()
    box = sig.in_box[src]
    ap = np.where(box, mv.box_ap[src], mv.next_ap[src])
    stop_s = np.where(box, mv.box_stop_m[src], mv.next_stop_m[src])
    rel = mv.s_m[src] - (stop_s + world.ap_s_x[ap] - world.ap_s_stop[ap])
    d = view.d_m[src]
    m = world.ap_cross_m[ap]  # (n, 2, 2, 2)
    s_cross = world.ap_cross_s0[ap] + m[:, :, 0, 0] * rel[:, None] + m[:, :, 0, 1] * d[:, None]
    s_cross = s_cross - 0.5 * mv.width_m[src][:, None] - 0.5
    cw = world.ap_cross_cw[ap]  # (n, 2)
    return block_all_lanes(world, cw.ravel(), s_cross.ravel())


def block_all_lanes(world: World, cw: np.ndarray, s_m: np.ndarray) -> Obstacles:
    """Obstacles at ``s`` in every lane (bike lane included) of carriageways ``cw``."""
    n1 = world.layout.n_lanes + 1
    lanes = np.arange(n1)
    group = (cw[:, None] * n1 + lanes[None, :]).ravel()
    s = np.repeat(world.curves.wrap(cw, s_m), n1)
    return Obstacles(group=group, s_m=s)


@dataclass(frozen=True)
class Constraints:
    """What each mover reacts to, as perceived at the last perception step; (M,) each.

    Perception (sorting everyone into lanes) runs every few internal steps; in between, gaps
    follow the perceived leader's current position and the perceived obstacles' fixed positions.
    """

    lead_slot: np.ndarray
    """Slot of the mover ahead (-1 if none)."""
    lead_shift_m: np.ndarray
    """Laps between the leader's and the mover's unwrapped frames (0 on open carriageways)."""
    wall_at_m: np.ndarray
    """Unwrapped arc length of the nearest wall ahead (``inf``; also for movers ignoring walls)."""
    ped_at_m: np.ndarray
    """Unwrapped arc length of the nearest pedestrian obstacle ahead (``inf`` if none)."""
    must_stop: np.ndarray
    """Must stop at the next stop line."""

    @staticmethod
    def none(capacity: int) -> Constraints:
        inf = np.full(capacity, np.inf)
        return Constraints(
            np.full(capacity, -1), np.zeros(capacity), inf, inf.copy(), np.zeros(capacity, bool)
        )


def perceive(
    world: World, mv: Movers, view: MoverView, sig: SignalInfo, walls_: Obstacles, peds: Obstacles
) -> tuple[Constraints, MoverTable]:
    """Find every mover's leader and nearest wall / pedestrian obstacle in the lanes it uses."""
    mt = mover_table(world, mv, view, walls_, peds)
    gap, _, slot = constraint_gaps(world, mt, mv.capacity)
    front = mv.s_m + mv.half_len_m
    lead = slot[0]
    ls = np.maximum(lead, 0)
    shift = np.where(lead >= 0, gap[0] - (mv.s_m[ls] - mv.half_len_m[ls] - front), 0.0)
    heeds_walls = ~mv.runner & ~sig.in_box
    heeds_walls[_EGO] = not mv.runner[_EGO]
    cons = Constraints(
        lead_slot=lead,
        lead_shift_m=shift,
        wall_at_m=np.where(heeds_walls, gap[1] + front, np.inf),
        ped_at_m=gap[2] + front,
        must_stop=np.isfinite(sig.gap_m),
    )
    return cons, mt


def current_gaps(mv: Movers, c: Constraints) -> tuple[np.ndarray, np.ndarray]:
    """(4, M) gaps to leader, wall, pedestrian, stop line now, and (4, M) their speeds."""
    front = mv.s_m + mv.half_len_m
    ls = np.maximum(c.lead_slot, 0)
    has = c.lead_slot >= 0
    lead_gap = np.where(has, mv.s_m[ls] - mv.half_len_m[ls] - front + c.lead_shift_m, np.inf)
    stop_gap = np.where(c.must_stop, mv.next_stop_m - front, np.inf)
    gaps = np.stack([lead_gap, c.wall_at_m - front, c.ped_at_m - front, stop_gap])
    v_ahead = np.zeros_like(gaps)
    v_ahead[0] = np.where(has, mv.v_mps[ls], 0.0)
    return gaps, v_ahead


def _idm(mv: Movers, v0_eff: np.ndarray, gaps: np.ndarray, v_ahead: np.ndarray) -> np.ndarray:
    """IDM acceleration (M,) given (k, M) gaps to constraints and their speeds."""
    v = mv.v_mps
    brake = 2.0 * np.sqrt(mv.a_max_mps2 * mv.b_comf_mps2)
    s_star = mv.gap0_m + np.maximum(0.0, v * mv.headway_s + v * (v - v_ahead) / brake)
    interact = np.max((s_star / np.maximum(gaps, 0.05)) ** 2, axis=0)
    free = (v / np.maximum(v0_eff, 0.1)) ** 4
    a = np.minimum(mv.a_max_mps2 * (1.0 - free - interact), mv.a_max_mps2)
    return np.maximum(a, -mv.b_max_mps2)


def accelerate(
    world: World,
    mv: Movers,
    view: MoverView,
    gaps: np.ndarray,
    v_ahead: np.ndarray,
    ego: EgoModel,
    t_s: float,
    dt_s: float,
    rng: np.random.Generator,
) -> None:
    """Advance speeds and arc lengths one step (IDM, forced accelerations, the ego's lag)."""
    v0_eff = np.minimum(mv.v0_mps, world.speed_limit(mv.cw, mv.lane, view.s_mod))
    a = _idm(mv, v0_eff, gaps, v_ahead)
    forced = t_s < mv.force_until_s
    a = np.where(forced, mv.force_acc_mps2, a)
    lag = dt_s / ego.lag_s
    a_ego = mv.acc_mps2[_EGO] + (a[_EGO] - mv.acc_mps2[_EGO]) * min(1.0, lag)
    if ego.distracted[0] <= t_s < ego.distracted[1]:
        a_ego = min(float(mv.acc_mps2[_EGO]), 0.3)
    decay = np.exp(-dt_s / ego.noise_tau_s)
    kick = ego.noise_mps2 * np.sqrt(1 - decay**2) * rng.standard_normal()
    ego.noise[0] = ego.noise[0] * decay + kick
    mv.acc_mps2[:] = a
    mv.acc_mps2[_EGO] = a_ego
    a[_EGO] = a_ego + ego.noise[0] * min(1.0, mv.v_mps[_EGO] / 3.0)
    v_new = np.maximum(mv.v_mps + a * dt_s, 0.0)
    moved = world.curves.advance(
        view.piece, mv.s_m, view.s_mod, view.d_m, 0.5 * (mv.v_mps + v_new) * dt_s
    )
    mv.s_m[:] = np.where(mv.active, moved, mv.s_m)
    mv.v_mps[:] = np.where(mv.active, v_new, 0.0)


def start_lane_change(
    world: World,
    mv: Movers,
    view: MoverView,
    slots: np.ndarray,
    target: np.ndarray,
    duration_s: np.ndarray,
) -> None:
    """Begin a smooth lane change of ``slots`` into lanes ``target``, lasting ~``duration_s``."""
    mv.lc_on[slots] = True
    mv.lane_from[slots] = mv.lane[slots]
    mv.lane[slots] = target
    mv.lc_s0_m[slots] = mv.s_m[slots]
    mv.lc_d0_m[slots] = view.d_m[slots] - mv.bias_m[slots]
    mv.lc_d1_m[slots] = world.lane_d_table[target]
    shift = np.abs(mv.lc_d1_m[slots] - mv.lc_d0_m[slots])
    min_len = 1.875 * shift / np.tan(_MAX_LC_ANGLE_RAD)  # peak slope of the quintic is 1.875
    mv.lc_len_m[slots] = np.maximum(min_len, mv.v_mps[slots] * duration_s)
    if _EGO in slots.tolist():
        mv.lc_d0_m[_EGO] = world.lane_d_table[mv.lane_from[_EGO]]


def lane_change_decisions(
    world: World,
    mv: Movers,
    view: MoverView,
    table: LaneTable,
    lead_gap: np.ndarray,
    lead_v: np.ndarray,
    sig: SignalInfo,
    rng: np.random.Generator,
    dt_s: float,
) -> None:
    """Occasional lane changes: MOBIL-like incentive, gap acceptance (stricter for the ego)."""
    n = world.layout.n_lanes
    rate = np.where(np.arange(mv.capacity) == _EGO, 1 / 60.0, 1 / 25.0)
    cand = mv.active & ~mv.cyclist & ~mv.lc_on & ~mv.runner & (mv.v_mps > 4.0)
    cand &= (sig.dist_next_m > 50.0) & ~sig.in_box & (rng.random(mv.capacity) < rate * dt_s)
    if n < 2 or not cand.any():
        return
    slots = np.flatnonzero(cand)
    step = np.where(rng.random(len(slots)) < 0.5, -1, 1)
    target = mv.lane[slots] + step
    target = np.where((target < 0) | (target >= n), mv.lane[slots] - step, target)
    group = mv.cw[slots] * (n + 1) + target
    s = view.s_mod[slots]
    row_l, rear_l = table.ahead(group, s)
    row_f, front_f = table.behind(group, s)
    v = mv.v_mps[slots]
    half = mv.half_len_m[slots]
    ego = slots == _EGO
    margin = np.where(ego, 2.0, 1.0)
    gap_l = rear_l - (s + half)
    gap_f = (s - half) - front_f
    v_f = table.v_mps[row_f]
    safe = gap_l > margin * np.maximum(8.0, 0.8 * v + 2.0 * (v - table.v_mps[row_l]))
    safe &= gap_f > margin * np.maximum(8.0, 0.8 * v_f + 2.0 * (v_f - v))
    slow_leader = (lead_gap[slots] < 50.0) & (lead_v[slots] < mv.v0_mps[slots] - 1.0)
    want = slow_leader & (gap_l > lead_gap[slots] + 10.0) | (rng.random(len(slots)) < 0.25) & ~ego
    ok = safe & want
    duration = np.where(ego, rng.uniform(5.0, 6.5, len(slots)), rng.uniform(3.5, 5.5, len(slots)))
    start_lane_change(world, mv, view, slots[ok], target[ok], duration[ok])


def sample_drivers(kind: str, n: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """IDM parameters and box sizes for ``n`` new movers of ``kind`` (vehicle, cyclist, ego)."""
    u = lambda lo, hi: rng.uniform(lo, hi, n)  # noqa: E731
    if kind == "cyclist":
        return dict(
            length=u(1.7, 1.9),
            width=u(0.6, 0.8),
            v0=u(4.0, 6.5),
            headway=u(1.0, 1.5),
            a_max=u(0.6, 1.0),
            b_comf=u(1.2, 1.8),
            gap0=u(1.5, 2.5),
            b_max=np.full(n, 4.0),
            bias=u(-0.15, 0.15),
        )
    if kind == "ego":
        return dict(
            length=np.full(n, 4.85),
            width=np.full(n, 1.95),
            v0=u(10.5, 12.5),
            headway=u(1.7, 2.0),
            a_max=u(1.0, 1.4),
            b_comf=u(1.6, 2.0),
            gap0=u(2.5, 3.5),
            b_max=np.full(n, 7.5),
            bias=np.zeros(n),
            b_commit=np.full(n, _EGO_COMMIT_DECEL_MPS2),
        )
    length = u(4.0, 5.2)
    width = np.clip(1.8 + (length - 4.0) / 1.2 * 0.3 + rng.normal(0, 0.04, n), 1.8, 2.1)
    return dict(
        length=length,
        width=width,
        v0=np.clip(rng.normal(12.5, 1.5, n), 9.0, 16.0),
        headway=u(1.0, 1.8),
        a_max=u(1.0, 2.0),
        b_comf=u(1.5, 2.5),
        gap0=u(1.5, 3.0),
        b_max=np.full(n, 8.0),
        bias=u(-0.2, 0.2),
    )


def place_movers(
    mv: Movers,
    reg: Registry,
    slots: np.ndarray,
    params: dict[str, np.ndarray],
    cw: np.ndarray,
    lane: np.ndarray,
    s_m: np.ndarray,
    v_mps: np.ndarray,
    cyclist: bool,
    world: World,
) -> np.ndarray:
    """Fill ``slots`` with new movers; returns their uids."""
    kind = AgentType.CYCLIST if cyclist else AgentType.VEHICLE
    uid = reg.add(kind, params["length"], params["width"])
    mv.active[slots], mv.uid[slots], mv.cyclist[slots] = True, uid, cyclist
    mv.cw[slots], mv.lane[slots], mv.lane_from[slots] = cw, lane, lane
    mv.s_m[slots], mv.v_mps[slots], mv.acc_mps2[slots] = s_m, v_mps, 0.0
    mv.lc_on[slots], mv.commit[slots], mv.runner[slots] = False, -1, False
    mv.force_until_s[slots] = -np.inf
    mv.half_len_m[slots], mv.width_m[slots] = 0.5 * params["length"], params["width"]
    mv.v0_mps[slots], mv.headway_s[slots] = params["v0"], params["headway"]
    mv.a_max_mps2[slots], mv.b_comf_mps2[slots] = params["a_max"], params["b_comf"]
    mv.gap0_m[slots], mv.b_max_mps2[slots] = params["gap0"], params["b_max"]
    mv.bias_m[slots] = params["bias"]
    mv.b_commit_mps2[slots] = params.get("b_commit", np.full(len(slots), _COMMIT_DECEL_MPS2))
    mv.wrap_m[slots] = world.curves.wrap_m[cw]
    init_stops(world, mv, slots)
    return uid


def spawn_at_entries(
    world: World,
    mv: Movers,
    reg: Registry,
    table: LaneTable,
    rng: np.random.Generator,
    rate_per_lane_s: float,
    bike_rate_s: float,
    dt_s: float,
) -> None:
    """Poisson arrivals at the start of open carriageways, where the entry is clear."""
    n1 = world.layout.n_lanes + 1
    open_cw = np.flatnonzero(~world.curves.closed)
    if len(open_cw) == 0:
        return
    cw = np.repeat(open_cw, n1)
    lane = np.tile(np.arange(n1), len(open_cw))
    bike = lane == n1 - 1
    rate = np.where(bike, bike_rate_s, rate_per_lane_s)
    go = rng.random(len(cw)) < rate * dt_s
    if not go.any():
        return
    row, rear = table.ahead(cw * n1 + lane, np.full(len(cw), -1.0))
    go &= rear > 25.0
    for is_bike in (False, True):
        pick = np.flatnonzero(go & (bike == is_bike))
        slots = free_slots(mv.active, len(pick))
        pick = pick[: len(slots)]
        if len(pick) == 0:
            continue
        params = sample_drivers("cyclist" if is_bike else "vehicle", len(pick), rng)
        v = np.minimum(params["v0"] * 0.9, table.v_mps[row[pick]] + 2.0)
        v = np.where(np.isfinite(rear[pick]) & (table.owner[row[pick]] >= 0), v, params["v0"] * 0.9)
        s = np.full(len(pick), 0.0) + 0.5 * params["length"]
        place_movers(mv, reg, slots, params, cw[pick], lane[pick], s, v, is_bike, world)


def despawn(world: World, mv: Movers) -> np.ndarray:
    """Free the slots of movers that reached the end of an open carriageway; returns them."""
    gone = mv.active & (mv.s_m > world.curves.length_m[mv.cw] - 1.0) & ~world.curves.closed[mv.cw]
    gone[_EGO] = False
    mv.active[gone] = False
    mv.uid[gone] = -1
    return np.flatnonzero(gone)
