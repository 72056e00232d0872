"""Invariants of the internal simulation (carriageway frame): who drives / walks / parks where."""

from __future__ import annotations

import numpy as np
import pytest

from bcsac.schema import AgentType
from bcsac.synth import build_world
from bcsac.synth.generate import _rng
from bcsac.synth.hazards import HazardLog
from bcsac.synth.lights import plan_signals
from bcsac.synth.populate import Densities
from bcsac.synth.sim import Recording, Streams, simulate

from .conftest import CLEAN


@pytest.fixture(scope="module")
def rec() -> Recording:
    world = build_world(CLEAN)
    plan = plan_signals(len(world.inter_xy), _rng(CLEAN, 0, "signals"))
    streams = Streams(
        traffic=_rng(CLEAN, 0, "traffic"),
        ego=_rng(CLEAN, 0, "ego"),
        hazards=_rng(CLEAN, 0, "hazards"),
    )
    return simulate(
        world,
        plan,
        Densities(factor=1.0),
        HazardLog(pending=[]),
        streams,
        20.0,
        CLEAN.warmup_s,
        CLEAN.internal_rate_hz,
    )


def test_lanes_bike_lanes_parking_and_sidewalks(rec: Recording) -> None:
    lay = build_world(CLEAN).layout
    kinds = np.asarray(rec.registry.kind)
    on = rec.mover_uid >= 0
    kind = kinds[rec.mover_uid[on]]
    d = rec.mover_d[on]
    lanes_end = lay.n_lanes * lay.lane_w
    car, bike = d[kind == AgentType.VEHICLE], d[kind == AgentType.CYCLIST]
    assert car.min() > 0.7 and car.max() < lanes_end - 0.7  # vehicle centres well inside lanes
    assert len(bike) and bike.min() > lanes_end and bike.max() < lanes_end + lay.bike_w
    pk = rec.parked
    width = np.asarray(rec.registry.width_m)[pk.uid]
    assert (pk.d_m - 0.5 * width >= lanes_end + lay.bike_w - 1e-9).all()
    assert (pk.d_m + 0.5 * width <= lay.half_width_m).all()
    p_on = (rec.ped_uid >= 0) & (np.abs(rec.ped_d_dot) == 0)
    pd = rec.ped_d[p_on]
    assert (pd - 0.3 >= lay.half_width_m).all()
    assert (pd + 0.3 <= lay.half_width_m + lay.walk_w).all()


def test_ego_keeps_its_slot_and_moves_forward(rec: Recording) -> None:
    assert (rec.mover_uid[:, 0] == 0).all()
    assert (np.diff(rec.mover_s[:, 0]) >= 0).all()
    assert (rec.mover_v >= 0).all()
