"""Initial traffic: the ego, vehicles and cyclists along every lane, parked cars, pedestrians."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bcsac.schema import AgentType
from bcsac.synth.agents import Movers, Parked, Peds, Registry
from bcsac.synth.pedestrians import spawn_peds
from bcsac.synth.traffic import place_movers, sample_drivers
from bcsac.synth.world import SortedTable, World

__all__ = ["Densities", "populate", "make_parked"]

_SLOT_M = 6.5
"""Length of one parking slot."""


@dataclass(frozen=True)
class Densities:
    """Traffic amounts at ``traffic_density = 1`` times the density factor."""

    factor: float
    vehicle_spacing_m: float = 38.0
    """Mean spacing of moving vehicles along a lane."""
    cyclist_spacing_m: float = 220.0
    ped_spacing_m: float = 22.0
    """Mean spacing of pedestrians along a sidewalk."""
    parking_fill: float = 0.55
    """Share of parking slots taken."""
    entry_rate_per_lane_s: float = 0.25
    """Arrivals per second per lane at the open ends of the straight roads."""
    bike_entry_rate_s: float = 0.025
    ped_life_s: float = 100.0
    """Mean pedestrian lifetime (spawn rate = population / life)."""

    def ped_population(self, world: World) -> int:
        return int(round(world.curves.length_m.sum() / self.ped_spacing_m * self.factor))


def make_parked(world: World, reg: Registry, rng: np.random.Generator, fill: float) -> Parked:
    """Parked cars in the parking strips of straight road stretches away from intersections."""
    lay, curves = world.layout, world.curves
    cws, ss, gap_cw, gap_s = [], [], [], []
    for cw in range(world.n_cw):
        length = float(curves.length_m[cw])
        s = np.arange(0.5 * _SLOT_M + rng.uniform(0, _SLOT_M), length - _SLOT_M, _SLOT_M)
        c = np.full(s.shape, cw)
        straight = np.ones(s.shape, bool)
        for ds in (-0.5 * _SLOT_M, 0.0, 0.5 * _SLOT_M):
            straight &= curves.frame(c, s + ds)[3] == 0.0
        near = np.zeros(s.shape, bool)
        for s_x in world.ap_s_x[world.ap_cw == cw]:
            delta = np.abs(curves.wrap(c, s - s_x + 0.5 * length) - 0.5 * length)
            near |= delta < lay.half_width_m + lay.walk_w + 10.0
        ok = straight & ~near & (s > 8.0) & (s < length - 8.0)
        taken = ok & (rng.random(s.shape) < fill)
        cws.append(c[taken])
        ss.append(s[taken] + rng.uniform(-0.4, 0.4, int(taken.sum())))
        gap_cw.append(c[ok & ~taken])
        gap_s.append(s[ok & ~taken])
    cw_all, s_all = np.concatenate(cws), np.concatenate(ss)
    n = len(cw_all)
    car_len = rng.uniform(4.0, 5.2, n)
    width = np.clip(1.8 + (car_len - 4.0) / 1.2 * 0.3 + rng.normal(0, 0.04, n), 1.8, 2.1)
    uid = reg.add(AgentType.VEHICLE, car_len, width, parked=True)
    d = lay.park_d_m + rng.uniform(-0.15, 0.15, n)
    return Parked(
        uid=uid,
        cw=cw_all.astype(np.int64),
        s_m=s_all,
        d_m=d,
        gap_cw=np.concatenate(gap_cw).astype(np.int64),
        gap_s_m=np.concatenate(gap_s),
    )


def gap_table(world: World, parked: Parked) -> SortedTable:
    """Empty parking slots, for placing pedestrians between parked cars."""
    return SortedTable.build(parked.gap_cw, parked.gap_s_m, world.curves.wrap_m)[0]


def _lane_positions(
    length_m: float, closed: bool, spacing_m: float, min_gap_m: float, rng: np.random.Generator
) -> np.ndarray:
    """Centre arc lengths of movers along one lane: gaps ``min_gap + exponential``."""
    n_max = int(length_m / min_gap_m) + 2
    gaps = min_gap_m + rng.exponential(max(spacing_m - min_gap_m, 1.0), n_max)
    s = rng.uniform(0, spacing_m) + np.cumsum(gaps)
    return s[s < (length_m - min_gap_m if closed else length_m - 5.0)]


def _in_intersection(world: World, cw: int, s: np.ndarray) -> np.ndarray:
    """(n,) bool: arc lengths from 8 m before a stop line to 8 m past the crossing road."""
    c = np.full(s.shape, cw)
    s_mod = world.curves.wrap(c, s)
    nxt, nxt_s, prv, prv_s = world.stops.around(c, s_mod)
    box = world.ap_box_len_m[world.stop_ap[np.maximum(prv, 0)]]
    before = (nxt >= 0) & (nxt_s - s_mod < 8.0)
    inside = (prv >= 0) & (s_mod - prv_s < box + 8.0)
    return before | inside


def _initial_movers(
    world: World,
    dens: Densities,
    rng: np.random.Generator,
    ego_cw: int,
    ego_lane: int,
    ego_s: float,
) -> list[tuple[int, int, np.ndarray]]:
    """(cw, lane, s) batches of initial movers, keeping 30 m around the ego free."""
    n = world.layout.n_lanes
    out = []
    for cw in range(world.n_cw):
        length, closed = float(world.curves.length_m[cw]), bool(world.curves.closed[cw])
        for lane in range(n + 1):
            base = dens.cyclist_spacing_m if lane == n else dens.vehicle_spacing_m
            spacing = base / dens.factor
            s = _lane_positions(length, closed, spacing, 9.0 if lane < n else 4.0, rng)
            s = s[~_in_intersection(world, cw, s)]
            if cw == ego_cw and lane == ego_lane:
                delta = np.abs(
                    world.curves.wrap(np.full(s.shape, cw), s - ego_s + 0.5 * length) - 0.5 * length
                )
                s = s[delta > 30.0]
            out.append((cw, lane, s))
    return out


def populate(
    world: World,
    dens: Densities,
    rng: np.random.Generator,
) -> tuple[Movers, Peds, Parked, Registry]:
    """The ego (uid 0, slot 0) on the ring, moving traffic, parked cars and pedestrians."""
    reg = Registry()
    ego_cw = int(rng.integers(2))
    ego_lane = int(rng.integers(world.layout.n_lanes))
    ego_s = float(rng.uniform(0.0, world.curves.length_m[ego_cw]))
    batches = _initial_movers(world, dens, rng, ego_cw, ego_lane, ego_s)
    n_init = sum(len(b[2]) for b in batches)
    mv = Movers.allocate(int(1.3 * n_init) + 32)
    ego_params = sample_drivers("ego", 1, rng)
    place_movers(
        mv,
        reg,
        np.array([0]),
        ego_params,
        np.array([ego_cw]),
        np.array([ego_lane]),
        np.array([ego_s]),
        ego_params["v0"] * 0.8,
        False,
        world,
    )
    slot = 1
    for cw, lane, s in batches:
        bike = lane == world.layout.n_lanes
        params = sample_drivers("cyclist" if bike else "vehicle", len(s), rng)
        limit = world.speed_limit(
            np.full(s.shape, cw), np.full(s.shape, lane), world.curves.wrap(np.full(s.shape, cw), s)
        )
        v = np.minimum(params["v0"] * 0.85, limit)
        slots = np.arange(slot, slot + len(s))
        place_movers(
            mv, reg, slots, params, np.full(s.shape, cw), np.full(s.shape, lane), s, v, bike, world
        )
        room = mv.next_stop_m[slots] - (s + 0.5 * params["length"]) - 3.0
        mv.v_mps[slots] = np.minimum(v, np.sqrt(2.0 * 2.0 * np.maximum(room, 0.0)))
        slot += len(s)
    parked = make_parked(world, reg, rng, min(0.9, dens.parking_fill * dens.factor))
    n_peds = dens.ped_population(world)
    peds = Peds.allocate(int(1.3 * n_peds) + 16)
    spawn_peds(world, peds, reg, rng, n_peds)
    return mv, peds, parked, reg
