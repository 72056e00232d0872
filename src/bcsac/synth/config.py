"""Configuration of the synthetic driving-log generator."""

from __future__ import annotations

from dataclasses import dataclass

from bcsac.errors import ConfigError

__all__ = ["SynthConfig", "HazardEvent", "HAZARD_KINDS"]

HAZARD_KINDS: tuple[str, ...] = ("cut_in", "hard_brake", "ped_step_out", "red_light_runner")
"""Kinds of designed hazards, as :attr:`HazardEvent.kind` names them."""


@dataclass(frozen=True)
class SynthConfig:
    """What to generate: fleet, log length, rendering, sensor noise, traffic and hazards.

    The world is a two-way ring road (a rounded rectangle) crossed by up to two straight two-way
    roads, with signalised intersections, crosswalks, bike lanes, parking strips and sidewalks. The
    ego drives around the ring; everything is simulated at :attr:`internal_rate_hz` and rendered at
    :attr:`rate_hz`, so the motion does not depend on the output rate.
    """

    seed: int = 0
    """Seed of every random stream; a log is deterministic in ``(config, index)``."""
    num_logs: int = 8
    """How many logs :func:`bcsac.synth.generate` yields (indices ``0..num_logs-1``)."""
    minutes: float = 1.0
    """Length of each log, minutes."""
    rate_hz: float = 10.0
    """Native output rate of the rendering (observations per second per visible track)."""
    time_jitter_s: float = 0.0
    """Std of timestamp jitter (irregular sampling), clipped to 0.4 periods (times increase)."""
    position_noise_m: float = 0.02
    """Std of sensor-like noise on positions of all tracks (ego and objects)."""
    heading_noise_rad: float = 0.005
    """Std of sensor-like noise on headings."""
    velocity_noise_mps: float = 0.02
    """Std of sensor-like noise on the reported velocities."""
    hazard_rate_per_min: float = 0.5
    """Expected designed hazards per minute near the ego (0 disables them)."""
    hazard_kinds: tuple[str, ...] = HAZARD_KINDS
    """Which designed hazards to plan (a subset of :data:`HAZARD_KINDS`)."""
    num_vehicles: int = 3
    """Fleet size: log ``i`` comes from vehicle ``i % num_vehicles``."""
    num_days: int = 4
    """Days: log ``i`` is recorded on day ``(i // num_vehicles) % num_days`` after ``first_day``."""
    first_day: str = "2026-03-02"
    """Calendar day (UTC) of day 0, ``YYYY-MM-DD``."""
    traffic_density: float = 1.0
    """Scales the number of moving vehicles, pedestrians, cyclists and parked cars."""
    internal_rate_hz: float = 30.0
    """Rate of the internal simulation; independent of :attr:`rate_hz`."""
    warmup_s: float = 5.0
    """Simulated time before the log starts, so traffic has settled."""
    sensor_range_m: float = 80.0
    """Objects farther than this from the ego are not observed (a new track id on re-entry)."""
    lanes_per_direction: int = 2
    """Driving lanes per direction on every road."""
    lane_width_m: float = 3.5
    """Width of a driving lane."""
    bike_lane_width_m: float = 1.5
    """Width of the bike lane right of the driving lanes."""
    parking_width_m: float = 2.5
    """Width of the parking strip between the bike lane and the road edge."""
    sidewalk_width_m: float = 4.0
    """Width of the sidewalk outside each road edge; crosswalks have the same width."""
    ring_half_x_m: float = 150.0
    """Half extent of the ring road's centre line along x."""
    ring_half_y_m: float = 110.0
    """Half extent of the ring road's centre line along y."""
    ring_corner_radius_m: float = 40.0
    """Radius of the ring's rounded corners (centre line)."""
    cross_roads: int = 2
    """Straight roads crossing the ring: 0, 1 (along x) or 2 (along x and y, crossing mid-ring)."""
    cross_road_overhang_m: float = 60.0
    """How far the straight roads extend beyond the ring's outer edge."""
    map_resolution_m: float = 1.0
    """Vertex spacing of the map polylines."""

    def __post_init__(self) -> None:
        unknown = set(self.hazard_kinds) - set(HAZARD_KINDS)
        if unknown:
            raise ConfigError(f"unknown hazard kinds {sorted(unknown)}; known: {HAZARD_KINDS}")
        if self.rate_hz <= 0 or self.internal_rate_hz <= 0 or self.minutes <= 0:
            raise ConfigError("rate_hz, internal_rate_hz and minutes must be positive")


@dataclass(frozen=True)
class HazardEvent:
    """One designed hazard that actually happened in a log."""

    kind: str
    """One of :data:`HAZARD_KINDS`."""
    time_ns: int
    """Onset: lane change or braking starts, pedestrian starts to run, runner passes its stop."""
    track_id: str
    """Track of the hazard's actor (the cutting-in car, braking leader, pedestrian, runner)."""
    severity: float = 0.0
    """Designed severity in [0, 1] (1: shortest gap / time to conflict); long-tailed towards 1."""
