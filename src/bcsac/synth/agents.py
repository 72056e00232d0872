"""Agent state: fixed-capacity pools of slots, mutated in place by the simulation.

Every agent ever created gets a ``uid`` (0 is the ego) recorded in a :class:`Registry` with its
type and box; a slot holds one agent from spawn to despawn.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np

from bcsac.schema import AgentType

__all__ = ["Registry", "Movers", "Peds", "Parked", "free_slots"]


@dataclass
class Registry:
    """Metadata of every agent, indexed by uid."""

    kind: list[int] = field(default_factory=list)
    length_m: list[float] = field(default_factory=list)
    width_m: list[float] = field(default_factory=list)
    parked: list[bool] = field(default_factory=list)

    def add(
        self, kind: AgentType, length_m: np.ndarray, width_m: np.ndarray, parked: bool = False
    ) -> np.ndarray:
        """Register ``n`` new agents; returns their (n,) int64 uids."""
        start = len(self.kind)
        n = len(length_m)
        self.kind += [int(kind)] * n
        self.length_m += np.asarray(length_m, dtype=np.float64).tolist()
        self.width_m += np.asarray(width_m, dtype=np.float64).tolist()
        self.parked += [parked] * n
        return np.arange(start, start + n, dtype=np.int64)

    def __len__(self) -> int:
        return len(self.kind)


def _zeros(n: int, dtype: type = np.float64) -> np.ndarray:
    return np.zeros(n, dtype=dtype)


def _zeroed_fields(
    cls: type, capacity: int, ints: set[str], bools: set[str]
) -> dict[str, np.ndarray]:
    """(capacity,) zeros for every field of dataclass ``cls``: int64 for the fields in ``ints``,
    bool for those in ``bools``, float64 for the rest."""
    kwargs = {}
    for f in fields(cls):
        dtype = np.int64 if f.name in ints else bool if f.name in bools else np.float64
        kwargs[f.name] = _zeros(capacity, dtype)
    return kwargs


class _Pool:
    """A fixed number of slots; ``active`` marks the ones holding an agent."""

    active: np.ndarray

    @property
    def capacity(self) -> int:
        return int(self.active.shape[0])


@dataclass(frozen=True)
class Movers(_Pool):
    """Longitudinally simulated agents (ego in slot 0, vehicles, cyclists): IDM along a lane.

    All arrays are (M,) for ``M`` slots. Positions are ``(cw, s, d)``: arc length along the
    carriageway (unwrapped: it keeps growing around the ring) and offset right of its centre line.
    """

    active: np.ndarray
    uid: np.ndarray
    cyclist: np.ndarray
    cw: np.ndarray
    s_m: np.ndarray
    v_mps: np.ndarray
    acc_mps2: np.ndarray
    lane: np.ndarray
    """Current (target) lane; the bike lane is ``n_lanes``."""
    lane_from: np.ndarray
    lc_on: np.ndarray
    lc_s0_m: np.ndarray
    lc_len_m: np.ndarray
    lc_d0_m: np.ndarray
    lc_d1_m: np.ndarray
    bias_m: np.ndarray
    half_len_m: np.ndarray
    width_m: np.ndarray
    v0_mps: np.ndarray
    headway_s: np.ndarray
    a_max_mps2: np.ndarray
    b_comf_mps2: np.ndarray
    gap0_m: np.ndarray
    b_max_mps2: np.ndarray
    commit: np.ndarray
    """Approach (see :class:`World`) the mover has committed to cross on yellow, -1 if none."""
    b_commit_mps2: np.ndarray
    """A mover that would need more than this to stop at a yellow signal crosses instead."""
    force_until_s: np.ndarray
    force_acc_mps2: np.ndarray
    runner: np.ndarray
    """Ignores signals and crossing traffic until it has crossed approach ``commit``."""
    wrap_m: np.ndarray
    """Lap length of the carriageway (``inf`` on open ones)."""
    next_ap: np.ndarray
    """Approach of the next stop line ahead of the front (-1 if none)."""
    next_stop_m: np.ndarray
    """Its arc length, in the unwrapped frame of ``s_m``."""
    box_ap: np.ndarray
    """Approach whose stop line the front passed last (-1 if none)."""
    box_stop_m: np.ndarray
    """Its arc length, unwrapped."""

    @staticmethod
    def allocate(capacity: int) -> Movers:
        ints = {"uid", "cw", "lane", "lane_from", "commit", "next_ap", "box_ap"}
        bools = {"active", "cyclist", "lc_on", "runner"}
        kwargs = _zeroed_fields(Movers, capacity, ints, bools)
        kwargs["uid"][:] = -1
        kwargs["commit"][:] = -1
        kwargs["next_ap"][:] = -1
        kwargs["box_ap"][:] = -1
        kwargs["force_until_s"][:] = -np.inf
        kwargs["next_stop_m"][:] = np.inf
        kwargs["box_stop_m"][:] = -np.inf
        kwargs["wrap_m"][:] = np.inf
        for name in (
            "lc_len_m",
            "half_len_m",
            "width_m",
            "v0_mps",
            "headway_s",
            "a_max_mps2",
            "b_comf_mps2",
            "gap0_m",
            "b_max_mps2",
            "b_commit_mps2",
        ):
            kwargs[name][:] = 1.0  # harmless values for free slots (no 0/0 in the IDM)
        return Movers(**kwargs)


@dataclass(frozen=True)
class Peds(_Pool):
    """Pedestrians (P,): sidewalk walkers in their sidewalk's carriageway frame, and hazard
    pedestrians running across a road (``crossing_road``)."""

    active: np.ndarray
    uid: np.ndarray
    cw: np.ndarray
    s_m: np.ndarray
    d_m: np.ndarray
    direction: np.ndarray
    """+1 / -1: walking with / against the carriageway's ``s``; 0 standing."""
    lane: np.ndarray
    """Pedestrian lane across the sidewalk (see :meth:`Layout.walk_lane_d`)."""
    v_mps: np.ndarray
    v_des_mps: np.ndarray
    life: np.ndarray
    """Metres left to walk (walkers) or seconds left to stand (standing); despawn at 0."""
    wait_back_m: np.ndarray
    """How far before the kerb the pedestrian waits for the walk signal."""
    crossing_road: np.ndarray
    """True for a hazard pedestrian running across the road towards ``d < 0``."""
    start_s: np.ndarray
    """Time the hazard pedestrian starts to run."""
    wrap_m: np.ndarray
    """Lap length of the carriageway (``inf`` on open ones)."""
    cross: np.ndarray
    """Crosswalk the walker is on or walks towards next (-1 if none)."""
    cross_in_m: np.ndarray
    """That crosswalk's ``s_in`` in the unwrapped frame of ``s_m``."""

    @staticmethod
    def allocate(capacity: int) -> Peds:
        ints = {"uid", "cw", "direction", "cross", "lane"}
        bools = {"active", "crossing_road"}
        kwargs = _zeroed_fields(Peds, capacity, ints, bools)
        kwargs["uid"][:] = -1
        kwargs["cross"][:] = -1
        kwargs["wrap_m"][:] = np.inf
        return Peds(**kwargs)


@dataclass(frozen=True)
class Parked:
    """Parked cars (K,), static for the whole log, plus the free parking slots (for hazards)."""

    uid: np.ndarray
    cw: np.ndarray
    s_m: np.ndarray
    d_m: np.ndarray
    gap_cw: np.ndarray
    """(G,) int64: carriageway of each empty parking slot."""
    gap_s_m: np.ndarray
    """(G,) float64: centre of each empty parking slot."""


def free_slots(active: np.ndarray, n: int) -> np.ndarray:
    """Up to ``n`` lowest free slot indices."""
    return np.flatnonzero(~active)[:n]
