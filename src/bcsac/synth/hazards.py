"""Designed hazards near the ego: cut-ins, hard braking of the leader, pedestrians stepping out
between parked cars, red-light runners.

Hazards are planned up front (Poisson count, uniform times, long-tailed severity) and triggered
during the simulation as soon as the situation allows (e.g. a car in the next lane at about the
planned gap); a hazard whose situation never arises before its deadline is dropped.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from bcsac.schema import LightState
from bcsac.synth.agents import Movers, Parked, Peds, Registry, free_slots
from bcsac.synth.config import HAZARD_KINDS
from bcsac.synth.lights import SignalPlan
from bcsac.synth.pedestrians import RUNNER_ANTICIPATION_S, add_runner_ped, runner_visible_d
from bcsac.synth.tables import LaneTable
from bcsac.synth.traffic import (
    EgoModel,
    MoverView,
    SignalInfo,
    place_movers,
    sample_drivers,
    start_lane_change,
)
from bcsac.synth.world import SortedTable, World

__all__ = ["PlannedHazard", "HazardLog", "StepContext", "plan_hazards", "try_hazards"]

logger = logging.getLogger(__name__)

_EGO = 0
_Result = tuple[int, float, float] | None
"""A triggered hazard: (actor uid, onset, when the ego can first notice it) or None."""
_KIND_WEIGHTS = np.array([0.3, 0.3, 0.2, 0.2])
_WINDOW_S = {"cut_in": 20.0, "hard_brake": 20.0, "ped_step_out": 20.0, "red_light_runner": 30.0}
_LEAD_S = {"cut_in": 1.0, "hard_brake": 1.0, "ped_step_out": 2.0, "red_light_runner": 12.0}
"""Longest time from triggering a hazard to its onset."""
_MIN_SEPARATION_S = 5.0
_ATTEMPT_EVERY_S = 0.2
_LAPSE_S = 1.5
"""The ego's lapse of attention when a hazard becomes visible is ``_LAPSE_S * severity**2``."""


@dataclass(frozen=True)
class PlannedHazard:
    kind: str
    t_s: float
    """Earliest log time to trigger."""
    severity: float
    """In [0, 1], long-tailed towards 1."""


@dataclass
class HazardLog:
    """Pending hazards and the ones that happened: ``(kind, onset_s, uid, severity)``."""

    pending: list[PlannedHazard]
    happened: list[tuple[str, float, int, float]] = field(default_factory=list)
    last_s: float = -np.inf
    next_try_s: float = -np.inf


@dataclass(frozen=True)
class StepContext:
    """What a hazard trigger may look at or change in one step."""

    world: World
    plan: SignalPlan
    mv: Movers
    view: MoverView
    table: LaneTable
    sig: SignalInfo
    lead_gap: np.ndarray
    lead_slot: np.ndarray
    peds: Peds
    parked: Parked
    gaps: SortedTable
    reg: Registry
    rng: np.random.Generator
    t_s: float
    ego: EgoModel
    end_s: float
    """End of the log: hazards whose onset would fall after it are not started."""


def plan_hazards(
    rate_per_min: float,
    duration_s: float,
    rng: np.random.Generator,
    kinds: tuple[str, ...] = HAZARD_KINDS,
) -> list[PlannedHazard]:
    """Poisson number of hazards at uniform times; severity ``u**3`` (mostly mild, a long tail)."""
    if rate_per_min <= 0 or duration_s <= 8.0 or not kinds:
        return []
    n = int(rng.poisson(rate_per_min * duration_s / 60.0))
    times = np.sort(rng.uniform(3.0, duration_s - 5.0, n))
    allowed = [HAZARD_KINDS.index(k) for k in dict.fromkeys(kinds)]
    weights = _KIND_WEIGHTS[allowed] / _KIND_WEIGHTS[allowed].sum()
    picks = rng.choice(allowed, size=n, p=weights)
    severity = rng.random(n) ** 3
    return [
        PlannedHazard(HAZARD_KINDS[k], float(t), float(s))
        for k, t, s in zip(picks, times, severity, strict=True)
    ]


def try_hazards(c: StepContext, log: HazardLog) -> None:
    """Trigger the earliest due hazard whose situation is there; drop those past their deadline."""
    if not log.pending or c.t_s < log.next_try_s:
        return
    log.next_try_s = c.t_s + _ATTEMPT_EVERY_S
    for hz in [h for h in log.pending if c.t_s > h.t_s + _WINDOW_S[h.kind]]:
        logger.debug("hazard %s planned at %.1f s found no situation; dropped", hz.kind, hz.t_s)
        log.pending.remove(hz)
    if c.t_s < log.last_s + _MIN_SEPARATION_S:
        return
    for hz in [h for h in log.pending if h.t_s <= c.t_s]:
        if c.t_s + _LEAD_S[hz.kind] > c.end_s:
            continue
        result = _TRIGGERS[hz.kind](c, hz)
        if result is not None:
            uid, onset, noticed = result
            c.ego.distract(noticed, _LAPSE_S * hz.severity**2)
            log.happened.append((hz.kind, onset, uid, hz.severity))
            log.last_s = c.t_s
            log.pending.remove(hz)
            return


def _ego_ok(c: StepContext, min_speed_mps: float) -> bool:
    mv = c.mv
    return bool(mv.v_mps[_EGO] >= min_speed_mps and not mv.lc_on[_EGO])


def _cut_in(c: StepContext, hz: PlannedHazard) -> _Result:
    """A car in the next lane, just ahead, changes into the ego's lane briskly, leaving a time gap
    of ``0.1 + 2.4 * (1 - severity)`` seconds (and, if severe, brakes)."""
    mv, n = c.mv, c.world.layout.n_lanes
    if not _ego_ok(c, 4.0):
        return None
    lane = int(mv.lane[_EGO])
    target_gap = (0.1 + 2.4 * (1.0 - hz.severity)) * float(mv.v_mps[_EGO])
    tol = 2.0 + 1.0 * (c.t_s - hz.t_s)
    ego_front = c.view.s_mod[_EGO] + mv.half_len_m[_EGO]
    for adj in c.rng.permutation([x for x in (lane - 1, lane + 1) if 0 <= x < n]).tolist():
        row, rear = c.table.ahead(np.array([mv.cw[_EGO] * (n + 1) + adj]), c.view.s_mod[[_EGO]])
        k = int(c.table.owner[row[0]])
        gap = float(rear[0] - ego_front)
        if k < 0 or mv.cyclist[k] or mv.lc_on[k] or mv.runner[k] or mv.v_mps[k] < 4.0:
            continue
        fits = gap > 0.5 and abs(gap - target_gap) < tol
        room = c.lead_gap[_EGO] > gap + 2 * mv.half_len_m[k] + 3.0
        clear = c.sig.dist_next_m[k] > 40.0 and not c.sig.in_box[k]
        if fits and room and clear:
            duration = 3.0 - 1.6 * hz.severity
            start_lane_change(
                c.world, mv, c.view, np.array([k]), np.array([lane]), np.array([duration])
            )
            if hz.severity > 0.3:
                mv.force_acc_mps2[k] = -(1.0 + 4.0 * hz.severity)
                mv.force_until_s[k] = c.t_s + duration + 1.0
            return int(mv.uid[k]), c.t_s, c.t_s
    return None


def _hard_brake(c: StepContext, hz: PlannedHazard) -> _Result:
    """The ego's leader brakes at 6-8 m/s^2, to a stop or for a few seconds."""
    mv = c.mv
    k = int(c.lead_slot[_EGO])
    if not _ego_ok(c, 5.0) or k < 0 or mv.cyclist[k] or mv.runner[k] or mv.lc_on[k]:
        return None
    if c.lead_gap[_EGO] > 45.0 or mv.v_mps[k] < 6.0:
        return None
    decel = 6.0 + 2.0 * hz.severity
    mv.force_acc_mps2[k] = -decel
    mv.force_until_s[k] = c.t_s + min(mv.v_mps[k] / decel, float(c.rng.uniform(1.5, 3.5)))
    return int(mv.uid[k]), c.t_s, c.t_s


def _ped_step_out(c: StepContext, hz: PlannedHazard) -> _Result:
    """A pedestrian runs out between parked cars, timed to meet the ego ``ttc`` seconds later."""
    mv, lay = c.mv, c.world.layout
    if not _ego_ok(c, 5.0):
        return None
    cw, lane = int(mv.cw[_EGO]), int(mv.lane[_EGO])
    speed = 1.6 + 1.6 * hz.severity
    delay = 0.8
    d_seen = min(
        (lane + 1) * lay.lane_w + 0.7 + speed * RUNNER_ANTICIPATION_S, runner_visible_d(c.world)
    )
    t_reach = delay + (lay.half_width_m + 0.5 - d_seen) / speed
    ttc = 0.4 + 3.6 * (1.0 - hz.severity)
    want = c.view.s_mod[_EGO] + mv.half_len_m[_EGO] + mv.v_mps[_EGO] * (t_reach + ttc)
    want = float(c.world.curves.wrap(np.array(cw), np.array(want)))
    nxt, nxt_s, prv, prv_s = c.gaps.around(np.array([cw]), np.array([want]))
    found = ((nxt[0], nxt_s[0]), (prv[0], prv_s[0]))
    options = sorted([(abs(float(s) - want), float(s)) for row, s in found if row >= 0])
    for miss, s_gap in options:
        s_p = float(c.world.curves.wrap(np.array(cw), np.array(s_gap)))
        if miss > 6.0 or not _far_side_clear(c, cw, s_p):
            continue
        uid = add_runner_ped(c.world, c.peds, c.reg, cw, s_p, speed, c.t_s + delay)
        return (uid, c.t_s + delay, c.t_s + t_reach) if uid >= 0 else None
    return None


def _far_side_clear(c: StepContext, cw: int, s_m: float) -> bool:
    """No parked car on the other side of the road where a pedestrian crossing at ``s`` ends up."""
    w, pk = c.world, c.parked
    opp = int(w.cw_opposite[cw])
    s_opp = float(w.curves.length_m[cw]) - s_m
    half = 0.5 * np.asarray(c.reg.length_m)[pk.uid]
    near = (pk.cw == opp) & (np.abs(pk.s_m - s_opp) < half + 1.0)
    return not bool(near.any())


def _red_light_runner(c: StepContext, hz: PlannedHazard) -> _Result:
    """A car on the crossing road ignores its red and crosses the ego's path about when the ego
    (on green) gets there: ``delta`` seconds before or after it."""
    w, mv = c.world, c.mv
    ap = int(mv.next_ap[_EGO])
    if ap < 0 or not _ego_ok(c, 4.0):
        return None
    inter, phase = int(w.ap_inter[ap]), int(w.ap_phase[ap])
    if c.plan.state(c.t_s)[inter, phase] != LightState.GREEN:
        return None
    ego_front = mv.s_m[_EGO] + mv.half_len_m[_EGO]
    options = [(k, lane) for k in range(2) for lane in range(w.layout.n_lanes)]
    for pick in c.rng.permutation(len(options)).tolist():
        k, lane = options[pick]
        mm = w.ap_cross_m[ap, k]
        d_r, d_e = float(w.lane_d_table[lane]), float(c.view.d_m[_EGO])
        u = (d_r - mm[1, 1] * d_e) / mm[1, 0]
        s_conf = float(w.ap_cross_s0[ap, k] + mm[0, 0] * u + mm[0, 1] * d_e)
        dist_e = mv.next_stop_m[_EGO] + w.ap_s_x[ap] - w.ap_s_stop[ap] + u - ego_front
        t_e = dist_e / max(mv.v_mps[_EGO], 3.0)
        if not 2.5 <= t_e <= 8.0 or c.plan.green_left(c.t_s)[inter, phase] < t_e + 2.0:
            continue
        cw_r = int(w.ap_cross_cw[ap, k])
        ap_r = int(np.flatnonzero((w.ap_cw == cw_r) & (w.ap_inter == inter))[0])
        conf = _Conflict(cw=cw_r, ap=ap_r, lane=lane, s_m=s_conf, t_s=t_e + _runner_delta(hz))
        out = _spawn_runner(c, conf)
        if out is None:
            out = _jump_queue(c, conf)
        if out is not None:
            return out
    return None


@dataclass(frozen=True)
class _Conflict:
    """Where a red-light runner in ``lane`` of carriageway ``cw`` should cross the ego's path."""

    cw: int
    ap: int
    """The runner's approach to the ego's intersection."""
    lane: int
    s_m: float
    """Arc length on ``cw`` of the conflict point."""
    t_s: float
    """How long from now the runner should take to get there."""


def _runner_delta(hz: PlannedHazard) -> float:
    """Runner arrival minus ego arrival at the conflict point, s (0 at severity 1)."""
    sign = 1.0 if (hz.t_s * 1000.0) % 2.0 < 1.0 else -1.0
    return sign * 3.0 * (1.0 - hz.severity)


def _jump_queue(c: StepContext, conf: _Conflict) -> _Result:
    """The first car waiting at the red starts off about ``t_r`` before it would hit the ego."""
    w, mv = c.world, c.mv
    cw, ap_r, lane, s_conf, t_r = conf.cw, conf.ap, conf.lane, conf.s_m, conf.t_s
    group = np.array([cw * (w.layout.n_lanes + 1) + lane])
    row, front = c.table.behind(group, np.array([w.ap_s_stop[ap_r] + 0.5]))
    k = int(c.table.owner[row[0]])
    if k < 0 or mv.cyclist[k] or mv.v_mps[k] > 0.5 or w.ap_s_stop[ap_r] - front[0] > 4.0:
        return None
    accel = 2.5
    t_go = float(np.sqrt(2.0 * max(s_conf - 0.5 * float(mv.width_m[_EGO]) - front[0], 1.0) / accel))
    if abs(t_go - t_r) > 0.3:
        return None
    mv.runner[k], mv.commit[k] = True, ap_r
    mv.v0_mps[k], mv.a_max_mps2[k] = 12.0, accel
    return int(mv.uid[k]), c.t_s, c.t_s


def _spawn_runner(c: StepContext, conf: _Conflict) -> _Result:
    w, mv = c.world, c.mv
    cw, ap_r, lane, s_conf, t_r = conf.cw, conf.ap, conf.lane, conf.s_m, conf.t_s
    if t_r < 2.0 or w.curves.closed[cw]:
        return None
    params = sample_drivers("vehicle", 1, c.rng)
    half = 0.5 * float(params["length"][0])
    v_r = float(c.rng.uniform(11.0, 15.0))
    reach = s_conf - 0.5 * float(mv.width_m[_EGO]) - half
    s0 = reach - v_r * t_r
    if s0 < 5.0:
        s0, v_r = 5.0, (reach - 5.0) / t_r
    if v_r < 7.0 or s0 > w.ap_s_stop[ap_r] - 10.0:
        return None
    group = np.array([cw * (w.layout.n_lanes + 1) + lane])
    _, rear = c.table.ahead(group, np.array([s0 - 15.0]))
    _, front = c.table.behind(group, np.array([s0]))
    slots = free_slots(mv.active, 1)
    if rear[0] < w.ap_s_stop[ap_r] + 2.0 or front[0] > s0 - half - 15.0 or len(slots) == 0:
        return None
    params["v0"][:] = v_r
    params["headway"][:] = 1.0
    uid = place_movers(
        mv,
        c.reg,
        slots,
        params,
        np.array([cw]),
        np.array([lane]),
        np.array([s0]),
        np.array([v_r]),
        False,
        w,
    )
    mv.runner[slots], mv.commit[slots] = True, ap_r
    to_stop = w.ap_s_stop[ap_r] - (s0 + half)
    onset = c.t_s + to_stop / v_r
    noticed = c.t_s + max(to_stop - max(30.0, 3.0 * v_r), 0.0) / v_r
    return int(uid[0]), float(onset), float(noticed)


_TRIGGERS = {
    "cut_in": _cut_in,
    "hard_brake": _hard_brake,
    "ped_step_out": _ped_step_out,
    "red_light_runner": _red_light_runner,
}
