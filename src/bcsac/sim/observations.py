"""Ego-centric observations of a :class:`~bcsac.sim.scene.Scene` at one step (torch, batched).

Everything is expressed in the ego frame (centred on the ego box, x forward along its heading,
y to its left) and divided by the scales of :class:`~bcsac.sim.config.ObservationConfig`.
This is layout 2 (:data:`~bcsac.sim.config.OBSERVATION_VERSION`): the ego token also holds the
ego's last second of motion, its pose relative to the route and the route's bend ahead, the lead
agent in its corridor and the traffic light on its route (see :func:`ego_layout`).
Shapes: ``B`` scenes; ``K``, ``P``, ``L``, ``R`` the configured numbers of agents, road points,
lights and route points. Padded rows are zero and False in their mask. The features of each
group are listed in ``docs/simulator.md`` (## Observations) and in the constants below.

An :class:`Observer` packs a scene once (step-major agent and light tables, one road table) so
that a step is about 90 small tensor ops: index_select rows, rotate by one bmm, concatenate.
:func:`observe` keeps one Observer per live scene and configuration.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass, fields

import torch
import torch.nn.functional as F  # noqa: N812

from bcsac.errors import RequestError
from bcsac.schema import AgentType, LightState, MapFeatureType
from bcsac.sim.config import ObservationConfig
from bcsac.sim.geometry import RouteTable
from bcsac.sim.metrics import route_projection
from bcsac.sim.scene import Scene

__all__ = [
    "EGO_FEATURES",
    "ego_features",
    "ego_layout",
    "backfill_trail",
    "past_states",
    "AGENT_FEATURES",
    "ROAD_FEATURES",
    "LIGHT_FEATURES",
    "ROUTE_FEATURES",
    "Observation",
    "Observer",
    "observe",
    "observer_for",
    "observers_of",
    "ego_cell",
    "observation_shapes",
]

NUM_AGENT_TYPES = len(AgentType)
NUM_MAP_TYPES = len(MapFeatureType)
NUM_LIGHT_STATES = len(LightState)
EGO_BASE = 3
"""speed / speed_scale, length / size_scale, width / size_scale."""
LEAD_FEATURES = 4
"""present, gap_m / position_scale (the horizon when absent), lead speed along the ego heading /
speed_scale, closing speed / speed_scale."""
ROUTE_POSE = 3
"""lateral offset of the ego from the route / size_scale (positive: the ego is left of it), cos,
sin of the route direction in the ego frame."""


def ego_layout(cfg: ObservationConfig) -> dict[str, slice]:
    """Where each group of the ego token lies: base, history (x, y / history_scale, speed /
    speed_scale per past state, nearest first), route (:data:`ROUTE_POSE`, then x, y /
    position_scale of the route at each ``route_probe_m``), lead (:data:`LEAD_FEATURES`), follower
    (the same for the nearest agent behind the ego in its corridor: gap behind, its speed, how
    fast it closes in), light
    (present, distance along the route / position_scale (the horizon when absent), one-hot
    LightState of the nearest light on the route ahead)."""
    sizes = {
        "base": EGO_BASE,
        "history": 3 * cfg.history_steps,
        "route": ROUTE_POSE + 2 * len(cfg.route_probe_m),
        "lead": LEAD_FEATURES,
        "follower": LEAD_FEATURES,
        "light": 2 + NUM_LIGHT_STATES,
    }
    out, start = {}, 0
    for name, n in sizes.items():
        out[name] = slice(start, start + n)
        start += n
    return out


def ego_features(cfg: ObservationConfig) -> int:
    """Width of the ego token for ``cfg``."""
    return ego_layout(cfg)["light"].stop


EGO_FEATURES = ego_features(ObservationConfig())
"""Width of the ego token with the default :class:`ObservationConfig` (35)."""
AGENT_FEATURES = 8 + NUM_AGENT_TYPES
"""x, y (/ position_scale), cos, sin of the relative heading, relative vx, vy (/ speed_scale),
length, width (/ size_scale), one-hot AgentType (4): 12."""
ROAD_FEATURES = 4 + NUM_MAP_TYPES
"""x, y (/ position_scale), direction cos, sin in the ego frame, one-hot MapFeatureType (5): 9."""
LIGHT_FEATURES = 2 + NUM_LIGHT_STATES
"""x, y (/ position_scale), one-hot LightState at the step (4): 6."""
ROUTE_FEATURES = 2
"""x, y (/ position_scale)."""


@dataclass(frozen=True)
class Observation:
    """What the policy sees at one step, for B scenes."""

    ego: torch.Tensor
    """(B, ego_features(cfg)) float: see :func:`ego_layout`."""
    agents: torch.Tensor
    """(B, K, AGENT_FEATURES) float: the K nearest valid agents, nearest first."""
    agents_mask: torch.Tensor
    """(B, K) bool."""
    road: torch.Tensor
    """(B, P, ROAD_FEATURES) float: the road points listed for the ego's index cell, then those
    of the cell ``road_lookahead_m`` ahead, each nearest to its cell's centre first."""
    road_mask: torch.Tensor
    """(B, P) bool."""
    lights: torch.Tensor
    """(B, L, LIGHT_FEATURES) float: the L nearest traffic lights, nearest first."""
    lights_mask: torch.Tensor
    """(B, L) bool."""
    route: torch.Tensor
    """(B, R, ROUTE_FEATURES) float: the next R route points from the ego's projection on."""
    route_mask: torch.Tensor
    """(B, R) bool."""

    def to(self, device: torch.device | str) -> Observation:
        """The same observation on ``device``."""
        return Observation(**{f.name: getattr(self, f.name).to(device) for f in fields(self)})


def observation_shapes(cfg: ObservationConfig) -> dict[str, tuple[int, ...]]:
    """Per-scene shape of each :class:`Observation` field (without the batch axis)."""
    return {
        "ego": (ego_features(cfg),),
        "agents": (cfg.num_agents, AGENT_FEATURES),
        "agents_mask": (cfg.num_agents,),
        "road": (cfg.num_road_points, ROAD_FEATURES),
        "road_mask": (cfg.num_road_points,),
        "lights": (cfg.num_lights, LIGHT_FEATURES),
        "lights_mask": (cfg.num_lights,),
        "route": (cfg.num_route_points, ROUTE_FEATURES),
        "route_mask": (cfg.num_route_points,),
    }


_FAR2 = 1e30
"""Squared distance added to invalid entries before a nearest search."""


def _one_hot(code: torch.Tensor, n: int, dtype: torch.dtype) -> torch.Tensor:
    """(...) int codes -> (..., n) one-hot (codes outside 0..n-1 give all zeros)."""
    return (code[..., None] == torch.arange(n, device=code.device)).to(dtype)


def _pad(x: torch.Tensor, n: int) -> torch.Tensor:
    """Zero-pad (or cut) axis 1 of ``x`` to ``n``."""
    if x.shape[1] >= n:
        return x[:, :n]
    return F.pad(x, [0, 0] * (x.dim() - 2) + [0, n - x.shape[1]])


def _rows(table: torch.Tensor) -> torch.Tensor:
    """(B, N, F) -> (B * N, F) contiguous, with one zero row when empty (so 0 can be indexed)."""
    flat = table.reshape(-1, table.shape[-1]).contiguous()
    return flat if flat.shape[0] else flat.new_zeros(1, flat.shape[-1])


def _rotate(pairs: torch.Tensor, rot: torch.Tensor) -> torch.Tensor:
    """(B, N, 2m) rows of m vectors, (B, 2, 2) rotations -> the vectors times ``rot``."""
    n_b, n, width = pairs.shape
    return torch.bmm(pairs.reshape(n_b, n * width // 2, 2), rot).reshape(n_b, n, width)


def _nearest(
    dx: torch.Tensor, dy: torch.Tensor, valid: torch.Tensor, n: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, N) offsets from the ego and mask -> indices (B, min(n, N)) of the nearest valid ones,
    nearest first, and their mask (False where fewer are valid)."""
    dist = dx * dx + dy * dy + (~valid) * _FAR2  # additive: torch.where is slow on CPU here
    d, idx = torch.topk(dist, min(n, dist.shape[1]), dim=1, largest=False, sorted=True)
    return idx, d < 0.5 * _FAR2


def ego_cell(scene: Scene, xy: torch.Tensor) -> torch.Tensor:
    """(B, 2) positions, local frame -> (B,) int64 flat index of their grid cell (clamped)."""
    nx, ny = scene.grid_shape
    ij = torch.floor((xy - scene.grid_origin) / scene.grid_cell_m).long()
    return ij[:, 0].clamp(0, nx - 1) * ny + ij[:, 1].clamp(0, ny - 1)


@dataclass(frozen=True)
class _Frame:
    """The ego frame of B states."""

    xy: torch.Tensor
    """(B, 1, 2) ego position, local scene frame."""
    rot: torch.Tensor
    """(B, 2, 2): (p - xy) @ rot is p in the ego frame."""
    vel: torch.Tensor
    """(B, 1, 2) ego velocity, scene axes."""

    @staticmethod
    def of(ego_state: torch.Tensor) -> _Frame:
        cos, sin = torch.cos(ego_state[:, 2]), torch.sin(ego_state[:, 2])
        rot = torch.stack([cos, -sin, sin, cos], dim=1).view(-1, 2, 2)
        vel = ego_state[:, 3:4, None] * rot[:, None, :, 0]  # speed * (cos, sin)
        return _Frame(ego_state[:, None, :2], rot, vel)


class Observer:
    """:func:`observe` for one scene: packs its tensors once, then ``observer(t, ego_state)``.

    Holds step-major copies of the agent states (about 1.2x ``agent_xy + agent_vel``) and of the
    one-hot light states, and one (B * Pm, 9) road table; it keeps no reference to the scene.
    """

    def __init__(self, scene: Scene, cfg: ObservationConfig | None = None) -> None:
        self.cfg = cfg = cfg or ObservationConfig()
        width = scene.road_cells.shape[2]
        if width < cfg.num_road_points:
            raise RequestError(
                f"the scene's road_cells list {width} points per cell, fewer than "
                f"num_road_points={cfg.num_road_points}; build it with this ObservationConfig"
            )
        self.num_steps = scene.num_steps
        self.dt_s = scene.dt_s
        self._ego_length = scene.ego_size[:, 0]
        dev, dtype = scene.ego_log.device, scene.ego_log.dtype
        n_b = scene.batch_size
        self._batch = torch.arange(n_b, device=dev)[:, None]
        self._ego_size = scene.ego_size / cfg.size_scale_m
        self._pack_agents(scene, dtype)
        self._pack_road(scene, dtype)
        self._pack_lights(scene, dtype)
        self._pack_route(scene)

    def _pack_agents(self, scene: Scene, dtype: torch.dtype) -> None:
        n_b, n_a, n_k = scene.agent_valid.shape
        h = scene.agent_heading
        dyn = torch.cat([scene.agent_xy, torch.stack([h.cos(), h.sin()], -1), scene.agent_vel], -1)
        self._agent_dyn = (
            dyn.permute(2, 0, 1, 3).contiguous().view(n_k, n_b * n_a, 6)
        )  # x y cos sin vx vy
        self._agent_valid = scene.agent_valid.permute(2, 0, 1).contiguous()  # (K, B, A)
        kind = _one_hot(scene.agent_type, NUM_AGENT_TYPES, dtype)
        self._agent_static = _rows(torch.cat([scene.agent_size / self.cfg.size_scale_m, kind], -1))
        pos, vel = 1.0 / self.cfg.position_scale_m, 1.0 / self.cfg.speed_scale_mps
        self._agent_scale = torch.tensor([pos, pos, 1, 1, vel, vel], dtype=dtype, device=h.device)
        self._agent_off = self._batch * n_a

    def write_agents(
        self,
        t: int,
        mask: torch.Tensor,
        xy: torch.Tensor,
        heading: torch.Tensor,
        vel: torch.Tensor,
    ) -> None:
        """Overwrite the agent states at step t where ``mask`` (B, A) holds with centres
        (B, A, 2), headings (B, A) and velocities (B, A, 2) (the reactive agents of
        :mod:`bcsac.sim.reactive`); in place."""
        dyn = torch.cat([xy, heading.cos()[..., None], heading.sin()[..., None], vel], -1)
        row = self._agent_dyn[t]  # (B * A, 6)
        row.copy_(torch.where(mask.reshape(-1, 1), dyn.reshape(-1, 6).to(row.dtype), row))

    def _pack_road(self, scene: Scene, dtype: torch.dtype) -> None:
        kind = _one_hot(scene.road_type, NUM_MAP_TYPES, dtype)
        self._road = _rows(torch.cat([scene.road_xy, scene.road_dir, kind], -1))  # x y dx dy type
        n_b, n_c, _ = scene.road_cells.shape
        self._road_cells = _rows(scene.road_cells[..., : self.cfg.num_road_points])
        self._road_off = self._batch * scene.road_xy.shape[1]
        self._cell_off = self._batch[:, 0] * n_c
        self._grid_origin, self._cell_m = scene.grid_origin, scene.grid_cell_m
        self._grid_shape = scene.grid_shape
        pos = 1.0 / self.cfg.position_scale_m
        self._road_scale = torch.tensor([pos, pos, 1, 1], dtype=dtype, device=self._road.device)

    def _pack_lights(self, scene: Scene, dtype: torch.dtype) -> None:
        n_b, n_l, n_k = scene.light_state.shape
        state = _one_hot(scene.light_state.permute(2, 0, 1), NUM_LIGHT_STATES, dtype)
        self._light_state = state.contiguous().view(n_k, n_b * n_l, NUM_LIGHT_STATES)
        if n_l == 0:
            self._light_state = torch.zeros(
                n_k, 1, NUM_LIGHT_STATES, dtype=dtype, device=state.device
            )
        self._light_xy = _rows(scene.light_xy)
        self._light_x, self._light_y = scene.light_xy[..., 0], scene.light_xy[..., 1]
        self._light_valid = scene.light_valid
        self._light_off = self._batch * n_l
        table = RouteTable.build(scene.route_xy, scene.route_s, scene.route_valid)
        s_light, dist = route_projection(table, scene.light_xy)  # static: done once per scene
        on_route = scene.light_valid & (dist <= self.cfg.light_route_m)
        self._light_s = s_light + (~on_route) * _FAR2  # (B, L); off the route: never ahead

    def _pack_route(self, scene: Scene) -> None:
        xy, valid = scene.route_xy, scene.route_valid
        step = torch.diff(xy, dim=1) * (valid[:, 1:] & valid[:, :-1])[..., None]
        step = F.pad(step, (0, 0, 0, 1))  # (B, R, 2): to the next valid point, 0 at the end
        self._route = _rows(torch.cat([xy, step], dim=-1))  # x y step_x step_y
        self._route_x, self._route_y = xy[..., 0], xy[..., 1]
        self._route_valid = valid
        self._route_xy = _rows(xy)
        self._route_off = self._batch * xy.shape[1]
        self._route_steps = torch.arange(self.cfg.num_route_points, device=xy.device)
        self._route_s = scene.route_s.contiguous()
        self._route_last = valid.sum(dim=1).clamp(min=1) - 1
        self._probe_m = torch.tensor(self.cfg.route_probe_m, dtype=xy.dtype, device=xy.device)

    def __call__(
        self, t: int, ego_state: torch.Tensor, past: torch.Tensor | None = None
    ) -> Observation:
        """The observation at step ``t`` (0 .. num_steps) of ego states (B, 4); ``past`` (B, H, 4)
        are the ego's states ``history_stride``, 2 x, ... steps earlier (:func:`past_states`;
        None: as if it had driven at constant speed and heading, :func:`backfill_trail`)."""
        if not 0 <= t <= self.num_steps:
            raise IndexError(f"step {t} is outside 0..{self.num_steps}")
        frame = _Frame.of(ego_state)
        agents, agents_mask = self._agents(t, frame)
        road, road_mask = self._road_points(frame)
        lights, lights_mask = self._lights(t, frame)
        route, route_mask, route_idx = self._route_points(frame)
        a_idx, direction, s_ego = self._route_pose(frame, route_idx[:, 0])
        if past is None:
            past = past_states(backfill_trail(ego_state, self.dt_s, self.cfg), self.cfg)
        ego = torch.cat(
            [
                ego_state[:, 3:4] / self.cfg.speed_scale_mps,
                self._ego_size,
                self._history(past, frame),
                self._route_features(frame, a_idx, direction, s_ego),
                self._lead(agents, agents_mask, ego_state),
                self._lead(agents, agents_mask, ego_state, side=-1.0),
                self._light_on_route(t, s_ego),
            ],
            dim=-1,
        )
        return Observation(
            ego=ego,
            agents=agents,
            agents_mask=agents_mask,
            road=road,
            road_mask=road_mask,
            lights=lights,
            lights_mask=lights_mask,
            route=route,
            route_mask=route_mask,
        )

    def _agents(self, t: int, frame: _Frame) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, K, AGENT_FEATURES) features of the K nearest agents valid at step t, (B, K)."""
        n_b, n_a = self._agent_valid.shape[1:]
        dyn = self._agent_dyn[t]  # (B * A, 6)
        xy = dyn.view(n_b, n_a, 6)
        dx, dy = xy[..., 0] - frame.xy[..., 0], xy[..., 1] - frame.xy[..., 1]
        idx, mask = _nearest(dx, dy, self._agent_valid[t], self.cfg.num_agents)
        flat = (idx + self._agent_off).view(-1)
        origin = torch.cat([frame.xy, torch.zeros_like(frame.xy), frame.vel], dim=-1)
        rel = dyn.index_select(0, flat).view(n_b, -1, 6) - origin
        rel = _rotate(rel, frame.rot) * self._agent_scale
        static = self._agent_static.index_select(0, flat).view(n_b, -1, 6)
        feats = torch.cat([rel, static], dim=-1) * mask[..., None]
        return _pad(feats, self.cfg.num_agents), _pad(mask, self.cfg.num_agents)

    def _cell(self, xy: torch.Tensor) -> torch.Tensor:
        """(B, 2) positions -> (B,) flat row of their cell in the packed cell lists."""
        nx, ny = self._grid_shape
        ij = torch.floor((xy - self._grid_origin) / self._cell_m).long()
        return ij[:, 0].clamp(0, nx - 1) * ny + ij[:, 1].clamp(0, ny - 1) + self._cell_off

    def _road_points(self, frame: _Frame) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, P, ROAD_FEATURES) features of the road points listed for the ego's cell and for the
        cell ``road_lookahead_m`` ahead, (B, P) mask."""
        n_p = self.cfg.num_road_points
        ahead = frame.xy[:, 0] + self.cfg.road_lookahead_m * frame.rot[:, :, 0]
        near = self._road_cells.index_select(0, self._cell(frame.xy[:, 0]))[:, : n_p - n_p // 2]
        far = self._road_cells.index_select(0, self._cell(ahead))[:, : n_p // 2]
        idx = torch.cat([near, far], dim=1)  # (B, P)
        mask = idx >= 0  # road_cells lists valid road points only
        flat = (idx.clamp(min=0) + self._road_off).view(-1)
        rows = self._road.index_select(0, flat).view(idx.shape[0], -1, ROAD_FEATURES)
        geo = rows[..., :4] - F.pad(frame.xy, (0, 2))
        geo = _rotate(geo, frame.rot) * self._road_scale
        return torch.cat([geo, rows[..., 4:]], dim=-1) * mask[..., None], mask

    def _lights(self, t: int, frame: _Frame) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, L, LIGHT_FEATURES) features of the L nearest lights, (B, L) mask."""
        dx, dy = self._light_x - frame.xy[..., 0], self._light_y - frame.xy[..., 1]
        idx, mask = _nearest(dx, dy, self._light_valid, self.cfg.num_lights)
        flat = (idx + self._light_off).view(-1)
        xy = self._light_xy.index_select(0, flat).view(idx.shape[0], -1, 2) - frame.xy
        xy = _rotate(xy, frame.rot) / self.cfg.position_scale_m
        state = self._light_state[t].index_select(0, flat).view(idx.shape[0], -1, NUM_LIGHT_STATES)
        feats = torch.cat([xy, state], dim=-1) * mask[..., None]
        return _pad(feats, self.cfg.num_lights), _pad(mask, self.cfg.num_lights)

    def route_start(self, xy: torch.Tensor) -> torch.Tensor:
        """(B, 1, 2) positions -> (B, 1) index of the first route point at or past their
        projection: the nearest valid point, or the next one when the position is beyond it."""
        dx, dy = self._route_x - xy[..., 0], self._route_y - xy[..., 1]
        near = (dx * dx + dy * dy + (~self._route_valid) * _FAR2).argmin(1, True)
        row = self._route.index_select(0, (near + self._route_off).view(-1))  # (B, 4)
        along = ((xy[:, 0] - row[:, :2]) * row[:, 2:]).sum(-1, keepdim=True)
        return near + (along > 0).long()  # step is 0 at the end: never past the last point

    def _route_points(self, frame: _Frame) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(B, R, 2) the next R route points in the ego frame, (B, R) mask (False past the end),
        (B, R) their route indices."""
        n_route = self._route_valid.shape[1]
        idx = self.route_start(frame.xy) + self._route_steps  # (B, R)
        mask = idx < n_route
        idx = idx.clamp(max=n_route - 1)
        mask &= self._route_valid.gather(1, idx)
        rows = self._route_xy.index_select(0, (idx + self._route_off).view(-1))
        xy = _rotate(rows.view(idx.shape[0], -1, 2) - frame.xy, frame.rot)
        return xy * (mask[..., None] / self.cfg.position_scale_m), mask, idx

    def _route_pose(
        self, frame: _Frame, start: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The route segment the ego projects onto, from the (B,) :meth:`route_start` index:
        (B,) index of its start point, (B, 2) unit direction (scene axes; 0 on a route of one
        point), (B,) arc length of the projection."""
        a_idx = (start - 1).clamp(min=0)
        row = self._route.index_select(0, a_idx + self._route_off[:, 0])  # x y step_x step_y
        length = row[:, 2:].norm(dim=-1, keepdim=True)
        direction = row[:, 2:] / length.clamp_min(1e-6)
        along = ((frame.xy[:, 0] - row[:, :2]) * direction).sum(-1)
        s_ego = self._route_s.gather(1, a_idx[:, None])[:, 0] + along
        return a_idx, direction, s_ego

    def _route_features(
        self, frame: _Frame, a_idx: torch.Tensor, direction: torch.Tensor, s_ego: torch.Tensor
    ) -> torch.Tensor:
        """(B, ROUTE_POSE + 2 * probes): lateral offset, route direction in the ego frame, and
        the route's position ``route_probe_m`` ahead of the projection (ego frame)."""
        start = self._route_xy.index_select(0, a_idx + self._route_off[:, 0])
        rel = frame.xy[:, 0] - start
        lateral = direction[:, 0] * rel[:, 1] - direction[:, 1] * rel[:, 0]
        local_dir = torch.bmm(direction[:, None], frame.rot)[:, 0]
        probe = s_ego[:, None] + self._probe_m  # (B, n)
        idx = torch.searchsorted(self._route_s, probe.contiguous())
        idx = torch.minimum(idx, self._route_last[:, None])
        pts = self._route_xy.index_select(0, (idx + self._route_off).view(-1))
        pts = _rotate(pts.view(idx.shape[0], -1, 2) - frame.xy, frame.rot)
        pts = pts.reshape(idx.shape[0], -1) / self.cfg.position_scale_m
        pose = torch.cat([lateral[:, None] / self.cfg.size_scale_m, local_dir], dim=-1)
        return torch.cat([pose, pts], dim=-1)

    def _history(self, past: torch.Tensor, frame: _Frame) -> torch.Tensor:
        """(B, H, 4) past ego states -> (B, 3H): x, y in the current ego frame / history_scale,
        speed / speed_scale, nearest first."""
        if past.shape[1] == 0:
            return past.new_zeros(past.shape[0], 0)
        xy = _rotate(past[..., :2] - frame.xy, frame.rot) / self.cfg.history_scale_m
        speed = past[..., 3:4] / self.cfg.speed_scale_mps
        return torch.cat([xy, speed], dim=-1).reshape(past.shape[0], -1)

    def _lead(
        self, agents: torch.Tensor, mask: torch.Tensor, ego_state: torch.Tensor, side: float = 1.0
    ) -> torch.Tensor:
        """(B, LEAD_FEATURES) of the nearest of the K observed agents in the ego's corridor,
        ahead of it (``side`` 1: the lead) or behind it (``side`` -1: the follower)."""
        cfg = self.cfg
        x, y = agents[..., 0] * (side * cfg.position_scale_m), agents[..., 1] * cfg.position_scale_m
        length, width = agents[..., 6] * cfg.size_scale_m, agents[..., 7] * cfg.size_scale_m
        in_lane = mask & (x > 0) & (y.abs() < cfg.corridor_half_width_m + 0.5 * width)
        gap = (x - 0.5 * (self._ego_length[:, None] + length)).clamp(min=0.0)
        gap = gap + (~in_lane) * _FAR2
        gap_m, lead = gap.min(dim=1)
        present = gap_m < cfg.horizon_m
        rel_vx = agents[..., 4].gather(1, lead[:, None])[:, 0] * cfg.speed_scale_mps * present
        speed = (ego_state[:, 3] + rel_vx) * present
        gap_m = torch.where(present, gap_m, torch.full_like(gap_m, cfg.horizon_m))
        closing = -side * rel_vx
        feats = [present.to(agents.dtype), gap_m / cfg.position_scale_m, speed, closing]
        feats[2:] = [f / cfg.speed_scale_mps for f in feats[2:]]
        return torch.stack(feats, dim=-1)

    def _light_on_route(self, t: int, s_ego: torch.Tensor) -> torch.Tensor:
        """(B, 2 + NUM_LIGHT_STATES) of the nearest traffic light ahead along the route (of all
        the scene's lights within ``light_route_m`` of the route polyline; their arc lengths are
        computed once per scene), with its state at step ``t``."""
        cfg = self.cfg
        along = self._light_s - s_ego[:, None]  # (B, L); off-route lights are ~1e30 away
        along = along + (along <= 0) * _FAR2
        if along.shape[1] == 0:
            along = torch.full_like(s_ego[:, None], _FAR2)
        dist, k = along.min(dim=1)
        present = dist < cfg.horizon_m
        rows = (k + self._light_off[:, 0]).clamp(max=self._light_state.shape[1] - 1)
        state = self._light_state[t].index_select(0, rows) * present[:, None]
        dist = torch.where(present, dist, torch.full_like(dist, cfg.horizon_m))
        head = torch.stack([present.to(state.dtype), dist / cfg.position_scale_m], dim=-1)
        return torch.cat([head, state], dim=-1)


def backfill_trail(ego_state: torch.Tensor, dt_s: float, cfg: ObservationConfig) -> torch.Tensor:
    """(B, 4) start states -> (B, history_steps * history_stride, 4) the states before them,
    oldest first, as if the ego had driven at its speed and heading (the trail a simulator starts
    an episode with)."""
    n = cfg.history_steps * cfg.history_stride
    back = torch.arange(n, 0, -1, device=ego_state.device, dtype=ego_state.dtype) * dt_s
    heading = ego_state[:, 2:3]
    dist = ego_state[:, 3:4] * back  # (B, n)
    x = ego_state[:, 0:1] - dist * torch.cos(heading)
    y = ego_state[:, 1:2] - dist * torch.sin(heading)
    rest = ego_state[:, None, 2:].expand(-1, n, 2)
    return torch.cat([torch.stack([x, y], dim=-1), rest], dim=-1)


def past_states(trail: torch.Tensor, cfg: ObservationConfig) -> torch.Tensor:
    """(B, N >= history_steps * history_stride, 4) previous states, oldest first -> (B, H, 4)
    the states ``history_stride``, 2 x, ... steps before the current one, nearest first."""
    idx = [trail.shape[1] - k * cfg.history_stride for k in range(1, cfg.history_steps + 1)]
    return trail[:, idx]


_OBSERVERS: dict[tuple[int, ObservationConfig], Observer] = {}


def observer_for(scene: Scene, cfg: ObservationConfig | None = None) -> Observer:
    """The :class:`Observer` of ``scene`` and ``cfg``, made on first use and dropped with the
    scene (the scene's tensors are taken as unchanging)."""
    cfg = cfg or ObservationConfig()
    key = (id(scene), cfg)
    observer = _OBSERVERS.get(key)
    if observer is None:
        observer = _OBSERVERS[key] = Observer(scene, cfg)
        weakref.finalize(scene, _OBSERVERS.pop, key, None)
    return observer


def observers_of(scene: Scene) -> list[Observer]:
    """The :class:`Observer` of ``scene`` made so far, one per configuration (for a writer of
    the scene's agents, :func:`bcsac.sim.env.write_agent_step`)."""
    return [obs for (sid, _), obs in _OBSERVERS.items() if sid == id(scene)]


def observe(
    scene: Scene,
    t: int,
    ego_state: torch.Tensor,
    cfg: ObservationConfig | None = None,
    past: torch.Tensor | None = None,
) -> Observation:
    """The observation of every scene at step ``t`` (0 .. num_steps) for ego states (B, 4)
    [x_m, y_m, heading_rad, speed_mps] in the scene's local frame, with the ego's ``past``
    states (B, H, 4) (:func:`past_states`; None: constant-speed backfill).

    The first call for a scene packs it (:class:`Observer`, kept while the scene lives).
    """
    return observer_for(scene, cfg)(t, ego_state, past)
