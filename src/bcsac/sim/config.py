"""Configuration of the simulator, its metrics, rewards and observations."""

from __future__ import annotations

from dataclasses import dataclass

from bcsac.dynamics import BicycleParams
from bcsac.errors import ConfigError


@dataclass(frozen=True)
class SimConfig:
    """How scenes are built and judged. Loadable from the ``[sim]`` table of a TOML file."""

    near_miss_m: float = 1.0
    """A step is a near miss when the ego box comes closer than this to another box (m)."""
    exact_candidates: int = 16
    """Agents per step whose exact box distance is computed: the nearest by a cheap lower bound.
    Exact whenever fewer agents than this are within ``near_miss_m`` (and 1 m) by that bound."""
    exact_within_m: float = 5.0
    """The simulator's fast path gives the exact ego-to-agent box distance below this (m) and a
    lower bound beyond it (collisions, near misses and the collision reward need it only below
    ``max(near_miss_m, collision_offset_m)``)."""
    grid_cell_m: float = 10.0
    """Cell size of the per-segment spatial index over road edges and road points (m)."""
    edge_margin_m: float = 20.0
    """A cell lists the road edges within this distance of it; farther from every edge the ego
    counts as off-road."""
    edge_tolerance_m: float = 0.02
    """Road-edge polylines are simplified to within about this distance (m): straight runs become
    one segment and gentle curves a few, which keeps the per-cell edge lists short."""
    edges_per_cell: int = 16
    """Road-edge segments listed per cell at most (the nearest ones); the index is trimmed to the
    largest count actually listed."""
    route_spacing_m: float = 2.0
    """The route polyline is resampled to this spacing."""
    agent_slots: int = 0
    """Pad the other-agent slots to at least this many (0: as the dataset has them)."""
    wheelbase_fraction: float = BicycleParams.wheelbase_fraction
    """Wheelbase as a fraction of the ego box length (as in inverse dynamics)."""
    rear_fraction: float = BicycleParams.rear_fraction
    """Rear axle to box centre, as a fraction of the wheelbase."""
    max_steer_rad: float = BicycleParams.max_steer_rad
    """Actions are clipped to this tire angle magnitude."""
    min_accel_mps2: float = BicycleParams.min_accel_mps2
    """Actions are clipped to this braking."""
    max_accel_mps2: float = BicycleParams.max_accel_mps2
    """Actions are clipped to this acceleration."""
    agents: str = "log"
    """How the other agents move: ``log`` replays their log exactly (non-reactive, the paper's
    setting); ``idm`` replays it until the log would drive an agent into the simulated ego, then
    that agent follows its logged path with IDM speed control behind the ego (docs/simulator.md,
    "Reactive agents"; :mod:`bcsac.sim.reactive`)."""

    def __post_init__(self) -> None:
        if self.agents not in AGENT_MODES:
            raise ConfigError(
                f"unknown agents mode {self.agents!r}: use {' or '.join(AGENT_MODES)} "
                "(log: the other agents replay their log; idm: they react to the ego)"
            )


AGENT_MODES = ("log", "idm")
"""The values of :attr:`SimConfig.agents`."""


@dataclass(frozen=True)
class RewardConfig:
    """The reward of the paper (docs/metrics.md). Loadable from the ``[reward]`` table of a TOML
    file."""

    collision_offset_m: float = 1.0
    """d_c_offset: R_collision = min(d_collision - offset, 0)."""
    offroad_offset_m: float = 1.0
    """d_o_offset: R_off-road = clip(-offset - d_to_edge, offroad_min, 0)."""
    offroad_min: float = -2.0
    """Lower clip of R_off-road."""
    collision_weight: float = 1.0
    """Weight of R_collision (the paper's ablations keep the two weights summing to 2)."""
    offroad_weight: float = 1.0
    """Weight of R_off-road."""
    binary: bool = False
    """Use -1 on a step with a collision or off-road event, else 0, instead of the shaped terms."""
    progress_weight: float = 0.0
    """Weight of an optional progress term: metres advanced along the route this step."""


OBSERVATION_VERSION = 2
"""The layout of :class:`~bcsac.sim.observations.Observation` this bcsac computes: 1 had the ego
token (speed, size) only; 2 adds the ego's recent motion, the route, the lead agent and the
traffic light on the route to it, and picks road points ahead of the ego."""


@dataclass(frozen=True)
class ObservationConfig:
    """Sizes of the ego-centric observation. Loadable from the ``[observation]`` table."""

    num_agents: int = 16
    """K nearest other agents."""
    num_road_points: int = 64
    """P road-graph points: P - P // 2 of them the nearest to the centre of the ego's grid cell,
    P // 2 the nearest to the centre of the cell ``road_lookahead_m`` ahead (the spatial index
    lists them per cell)."""
    num_lights: int = 8
    """L nearest traffic lights."""
    num_route_points: int = 32
    """R route points ahead of the ego, ``route_spacing_m`` apart (64 m at the default 2 m)."""
    position_scale_m: float = 50.0
    """Positions are divided by this."""
    speed_scale_mps: float = 20.0
    """Velocities are divided by this."""
    size_scale_m: float = 5.0
    """Box sizes are divided by this."""
    version: int = OBSERVATION_VERSION
    """Observation layout (see :data:`OBSERVATION_VERSION`); a run records it and a policy is
    only driven with the layout it was trained on."""
    history_steps: int = 3
    """Past ego states in the ego token: their position in the current ego frame and speed."""
    history_stride: int = 5
    """Simulator steps between two past states (3 x 5 steps = the last second at 15 Hz)."""
    history_scale_m: float = 10.0
    """Past positions are divided by this (the ego moves a few metres a second)."""
    road_lookahead_m: float = 25.0
    """Distance ahead of the ego, along its heading, of the second cell road points come from."""
    horizon_m: float = 60.0
    """The lead agent and the traffic light on the route are looked for within this distance; a
    missing one reads as this far away."""
    route_probe_m: tuple[float, ...] = (10.0, 25.0, 50.0)
    """Arc lengths ahead at which the ego token holds the route's position (its curvature)."""
    corridor_half_width_m: float = 1.5
    """An agent is the lead when its centre is ahead within this, plus half its width, of the
    ego's heading line (as the IDM policy's)."""
    light_route_m: float = 2.5
    """A traffic light (its stop point) is on the route when it lies ahead of the ego and within
    this of a route point ahead (route points are 2 m apart; lanes about 3.5 m)."""

    def __post_init__(self) -> None:
        if isinstance(self.route_probe_m, list):
            object.__setattr__(self, "route_probe_m", tuple(self.route_probe_m))
        if self.version != OBSERVATION_VERSION:
            raise ConfigError(
                f"observation version {self.version} is not the one this bcsac computes "
                f"({OBSERVATION_VERSION}); retrain the policy"
            )
        if min(self.num_agents, self.num_lights, self.num_road_points) < 0:
            raise ConfigError("num_agents, num_road_points and num_lights must be >= 0")
        if self.num_route_points < 1:
            raise ConfigError("num_route_points must be at least 1")
        if self.history_steps < 0 or self.history_stride < 1:
            raise ConfigError("history_steps must be >= 0 and history_stride >= 1")
