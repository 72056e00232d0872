"""The simulation loop: a Python loop over internal time steps, numpy over agents.

Every internal step (``internal_rate_hz``) moves the movers (IDM towards the perceived leader,
walls, pedestrians and stop lines, with their current positions); perception itself (sorting
everyone into lanes, signal decisions, lane changes, spawns) runs at :data:`PERCEIVE_HZ` and
pedestrians at :data:`PED_HZ`. Every slot's carriageway-frame state is recorded on these fixed
grids from ``t = 0`` to a little past the end; :mod:`bcsac.synth.render` turns that into
observations at any output rate.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from bcsac.schema import LightState
from bcsac.synth.agents import Movers, Parked, Peds, Registry
from bcsac.synth.hazards import HazardLog, StepContext, try_hazards
from bcsac.synth.lights import SignalPlan
from bcsac.synth.pedestrians import PedView, ped_obstacles, ped_step, ped_view, spawn_peds
from bcsac.synth.populate import Densities, gap_table, populate
from bcsac.synth.traffic import (
    Constraints,
    EgoModel,
    MoverTable,
    MoverView,
    Obstacles,
    SignalInfo,
    accelerate,
    advance_stops,
    current_gaps,
    despawn,
    lane_change_decisions,
    lateral,
    mover_table,
    perceive,
    signal_constraint,
    spawn_at_entries,
    walls,
)
from bcsac.synth.world import SortedTable, World

__all__ = ["Recording", "Streams", "simulate"]

logger = logging.getLogger(__name__)

_EGO = 0
PERCEIVE_HZ = 10.0
"""Rate of the movers' perception (sorting into lanes) and decisions; motion runs every step."""
PED_HZ = 5.0
"""Rate of the pedestrian simulation (interpolated smoothly to the output like everything)."""


@dataclass(frozen=True)
class Streams:
    """Independent random streams of one log's motion."""

    traffic: np.random.Generator
    ego: np.random.Generator
    hazards: np.random.Generator


@dataclass(frozen=True)
class Recording:
    """Carriageway-frame states at the internal steps of the log. ``R`` mover steps (``dt_s``
    apart), ``Rp`` pedestrian steps (``ped_dt_s`` apart, pedestrians are simulated more coarsely),
    ``M`` mover slots, ``P`` pedestrian slots; uid -1 marks a free slot."""

    dt_s: float
    ped_dt_s: float
    mover_uid: np.ndarray
    """(R, M) int32."""
    mover_cw: np.ndarray
    """(R, M) int8."""
    mover_s: np.ndarray
    """(R, M) float64: arc length (unwrapped)."""
    mover_d: np.ndarray
    mover_v: np.ndarray
    """(R, M) float64: ds/dt (reference arc length per second)."""
    mover_slope: np.ndarray
    """(R, M) float64: dd/ds."""
    ped_uid: np.ndarray
    """(Rp, P) int32."""
    ped_cw: np.ndarray
    ped_s: np.ndarray
    ped_d: np.ndarray
    ped_s_dot: np.ndarray
    ped_d_dot: np.ndarray
    ped_heading_rel: np.ndarray
    parked: Parked
    registry: Registry
    hazards: list[tuple[str, float, int, float]]
    """(kind, onset log seconds, uid, severity) of each hazard that happened."""


class _Recorder:
    """Preallocated (steps, slots) buffers filled step by step."""

    def __init__(self, n_steps: int, n_movers: int, n_ped_steps: int, n_peds: int) -> None:
        self.m = {k: np.zeros((n_steps, n_movers)) for k in ("s", "d", "v", "slope")}
        self.m_uid = np.full((n_steps, n_movers), -1, np.int32)
        self.m_cw = np.zeros((n_steps, n_movers), np.int8)
        self.p = {k: np.zeros((n_ped_steps, n_peds)) for k in ("s", "d", "s_dot", "d_dot", "hrel")}
        self.p_uid = np.full((n_ped_steps, n_peds), -1, np.int32)
        self.p_cw = np.zeros((n_ped_steps, n_peds), np.int8)

    def movers(self, i: int, mv: Movers, view: MoverView) -> None:
        if i >= len(self.m_uid):
            return
        self.m_uid[i] = np.where(mv.active, mv.uid, -1)
        self.m_cw[i] = mv.cw
        self.m["s"][i], self.m["d"][i] = mv.s_m, view.d_m
        self.m["v"][i], self.m["slope"][i] = mv.v_mps / view.stretch, view.slope

    def peds(self, i: int, peds: Peds, pv: PedView) -> None:
        if i >= len(self.p_uid):
            return
        self.p_uid[i] = np.where(peds.active, peds.uid, -1)
        self.p_cw[i] = peds.cw
        self.p["s"][i], self.p["d"][i] = peds.s_m, peds.d_m
        self.p["s_dot"][i], self.p["d_dot"][i] = pv.s_dot, pv.d_dot
        self.p["hrel"][i] = pv.heading_rel


@dataclass
class _State:
    world: World
    plan: SignalPlan
    dens: Densities
    mv: Movers
    peds: Peds
    parked: Parked
    reg: Registry
    ego: EgoModel
    hazards: HazardLog
    streams: Streams
    dt_s: float
    ped_every: int
    """Pedestrians advance every ``ped_every`` mover steps (a multiple of ``perceive_every``)."""
    perceive_every: int
    """Movers perceive leaders / obstacles / signals and decide lane changes this often."""
    gaps: SortedTable
    n_warm: int
    light: np.ndarray
    """(steps, I, 2) signal states of every step (warm-up included)."""
    green_left: np.ndarray
    light_ap: np.ndarray
    """(steps, A + 1) signal state of each approach (see :func:`_approach_lights`)."""
    ped_obs: Obstacles
    end_s: float
    cons: Constraints
    table: MoverTable
    sig: SignalInfo


def _perceive(st: _State, view: MoverView, light_ap: np.ndarray) -> None:
    """Signals, walls, leaders and obstacles of every mover (every ``perceive_every`` steps)."""
    w, mv = st.world, st.mv
    sig = signal_constraint(w, mv, light_ap)
    st.cons, st.table = perceive(w, mv, view, sig, walls(w, mv, view, sig), st.ped_obs)
    st.sig = sig
    passed = mv.runner & (mv.next_ap != mv.commit) & ~sig.in_box
    mv.runner[passed] = False


def _context(st: _State, view: MoverView, lead_gap: np.ndarray, t_s: float) -> StepContext:
    return StepContext(
        world=st.world,
        plan=st.plan,
        mv=st.mv,
        view=view,
        table=st.table.table,
        sig=st.sig,
        lead_gap=lead_gap,
        lead_slot=st.cons.lead_slot,
        peds=st.peds,
        parked=st.parked,
        gaps=st.gaps,
        reg=st.reg,
        rng=st.streams.hazards,
        t_s=t_s,
        ego=st.ego,
        end_s=st.end_s,
    )


def _ped_step(st: _State, i: int, rec: _Recorder | None, view: MoverView) -> None:
    """Pedestrians: record, refresh the obstacles they are for movers, advance, spawn."""
    w, k = st.world, i + st.n_warm
    dt = st.dt_s * st.ped_every
    pv = ped_view(w, st.peds)
    if rec is not None:
        rec.peds(i // st.ped_every, st.peds, pv)
    st.ped_obs = ped_obstacles(w, st.peds, pv)
    ped_step(w, st.peds, pv, st.light[k], st.green_left[k], i * st.dt_s, dt, st.mv, view)
    n_new = st.streams.traffic.poisson(st.dens.ped_population(w) / st.dens.ped_life_s * dt)
    if n_new:
        spawn_peds(w, st.peds, st.reg, st.streams.traffic, int(n_new))


def _step(st: _State, i: int, rec: _Recorder | None) -> None:
    w, mv, rng, t_s = st.world, st.mv, st.streams.traffic, i * st.dt_s
    view = lateral(w, mv, st.ego)
    if rec is not None:
        rec.movers(i, mv, view)
    slow = i % st.perceive_every == 0
    if i % st.ped_every == 0:
        _ped_step(st, i, rec, view)
    if slow:
        _perceive(st, view, st.light_ap[i + st.n_warm])
    gaps, v_ahead = current_gaps(mv, st.cons)
    accelerate(w, mv, view, gaps, v_ahead, st.ego, t_s, st.dt_s, st.streams.ego)
    advance_stops(w, mv)
    if slow:
        dt_slow = st.dt_s * st.perceive_every
        ctx = _context(st, view, gaps[0], t_s)
        if t_s >= 0.0:
            try_hazards(ctx, st.hazards)
        lane_change_decisions(w, mv, view, ctx.table, gaps[0], v_ahead[0], ctx.sig, rng, dt_slow)
        gone = despawn(w, mv)
        if len(gone):
            st.cons.lead_slot[np.isin(st.cons.lead_slot, gone)] = -1
        spawn_at_entries(
            w,
            mv,
            st.reg,
            st.table.table,
            rng,
            st.dens.entry_rate_per_lane_s * st.dens.factor,
            st.dens.bike_entry_rate_s * st.dens.factor,
            dt_slow,
        )


def _empty_table(world: World, mv: Movers) -> MoverTable:
    view = MoverView(
        s_mod=np.zeros(0),
        d_m=np.zeros(0),
        slope=np.zeros(0),
        group=np.zeros(0, np.int64),
        stretch=np.ones(0),
        piece=np.zeros(0, np.int64),
    )
    stub = Movers.allocate(0)
    return mover_table(world, stub, view, Obstacles.empty(), Obstacles.empty())


def _approach_lights(world: World, light: np.ndarray) -> np.ndarray:
    """(steps, A + 1) state of each approach's signal; the extra last column (index -1: no
    approach ahead) is always green."""
    green = np.full((len(light), 1), LightState.GREEN, np.int8)
    return np.concatenate([light[:, world.ap_inter, world.ap_phase], green], axis=1)


def simulate(
    world: World,
    plan: SignalPlan,
    dens: Densities,
    hazards: HazardLog,
    streams: Streams,
    duration_s: float,
    warmup_s: float,
    rate_hz: float,
) -> Recording:
    """Run warm-up and log; record from ``t = 0`` to a little past ``duration``."""
    dt = 1.0 / rate_hz
    perceive_every = max(1, int(round(rate_hz / PERCEIVE_HZ)))
    ped_every = perceive_every * max(1, int(round(PERCEIVE_HZ / PED_HZ)))
    mv, peds, parked, reg = populate(world, dens, streams.traffic)
    n_warm = int(round(warmup_s * rate_hz))
    n_ped = int(np.ceil(duration_s * rate_hz / ped_every - 1e-9)) + 2
    n_rec = max(int(np.ceil(duration_s * rate_hz - 1e-9)) + 2, ped_every * (n_ped - 1) + 1)
    t_all = np.arange(-n_warm, n_rec) * dt
    light = plan.state(t_all)
    st = _State(
        world=world,
        plan=plan,
        dens=dens,
        mv=mv,
        peds=peds,
        parked=parked,
        reg=reg,
        ego=EgoModel.sample(streams.ego),
        hazards=hazards,
        streams=streams,
        dt_s=dt,
        ped_every=ped_every,
        perceive_every=perceive_every,
        gaps=gap_table(world, parked),
        n_warm=n_warm,
        light=light,
        green_left=plan.green_s - plan.time_in_phase(t_all),
        light_ap=_approach_lights(world, light),
        ped_obs=Obstacles.empty(),
        end_s=duration_s - 1.0,
        cons=Constraints.none(mv.capacity),
        table=_empty_table(world, mv),
        sig=SignalInfo.none(mv.capacity),
    )
    rec = _Recorder(n_rec, mv.capacity, n_ped, peds.capacity)
    for i in range(-n_warm, n_rec):
        _step(st, i, rec if i >= 0 else None)
    logger.debug(
        "simulated %d agents (%d parked), %d hazards",
        len(reg),
        len(parked.uid),
        len(hazards.happened),
    )
    return Recording(
        dt_s=dt,
        ped_dt_s=dt * ped_every,
        mover_uid=rec.m_uid,
        mover_cw=rec.m_cw,
        mover_s=rec.m["s"],
        mover_d=rec.m["d"],
        mover_v=rec.m["v"],
        mover_slope=rec.m["slope"],
        ped_uid=rec.p_uid,
        ped_cw=rec.p_cw,
        ped_s=rec.p["s"],
        ped_d=rec.p["d"],
        ped_s_dot=rec.p["s_dot"],
        ped_d_dot=rec.p["d_dot"],
        ped_heading_rel=rec.p["hrel"],
        parked=parked,
        registry=reg,
        hazards=hazards.happened,
    )
