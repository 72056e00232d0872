"""Synthetic driving logs: a signalised ring-road town with traffic, pedestrians and hazards.

``generate_log(cfg, index)`` returns one :class:`bcsac.schema.RawLog`, deterministic in
``(cfg, index)``. The town (:mod:`~bcsac.synth.world`) is a two-way ring road crossed by straight
roads, with lanes, bike lanes, parking strips, sidewalks, crosswalks and fixed-time signals. Motion
is simulated at ``internal_rate_hz`` (:mod:`~bcsac.synth.sim`, :mod:`~bcsac.synth.traffic`,
:mod:`~bcsac.synth.pedestrians`, :mod:`~bcsac.synth.hazards`) and rendered at ``rate_hz`` by
cubic Hermite interpolation (:mod:`~bcsac.synth.render`), so renderings at different rates
describe the same motion.

>>> from bcsac.synth import SynthConfig, generate_log_with_events
>>> log, events = generate_log_with_events(SynthConfig(minutes=0.5), 0)  # doctest: +SKIP
"""

from bcsac.synth.config import HAZARD_KINDS, HazardEvent, SynthConfig
from bcsac.synth.generate import generate, generate_log, generate_log_with_events
from bcsac.synth.world import World, build_world

__all__ = [
    "HAZARD_KINDS",
    "HazardEvent",
    "SynthConfig",
    "World",
    "build_world",
    "generate",
    "generate_log",
    "generate_log_with_events",
]
